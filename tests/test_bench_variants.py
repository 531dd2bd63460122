"""`fieldloc bench --variant`: fieldloc with other configs in a top-level `variants` object of a method's shape."""

import pytest

from fieldloc.matching.config import FieldLevel
from fieldloc.service.bench.matching import run_bench
from fieldloc.service.config import Config

from conftest import fieldloc

pytestmark = pytest.mark.slow


def test_variants_have_a_methods_shape_and_run_fieldloc_with_their_config(kitti12):
    levels = list(Config().field.levels)
    levels[-1] = FieldLevel(resolution=0.2, sigma_hit=0.3, surface=True)
    wide = Config().model_copy(update={"field": Config().field.model_copy(update={"levels": levels})})
    result = run_bench(kitti12, Config(), limit=3, peer_names=[], progress=False,
                       variants={"same": Config(), "wide": wide})
    assert set(result["methods"]) == {"fieldloc"} and set(result["variants"]) == {"same", "wide"}
    fieldloc_ = result["methods"]["fieldloc"]
    for v in result["variants"].values():
        assert set(v) == {"p1", "p2"}
        assert set(v["p1"]) == set(fieldloc_["p1"]) and set(v["p2"]) == set(fieldloc_["p2"])
    same = result["variants"]["same"]
    # the default config as a variant is fieldloc again: the same poses (timings aside; P2's KISS-ICP runs on
    # threads, its last bits vary)
    assert same["p1"]["median_trans_m"] == fieldloc_["p1"]["median_trans_m"]
    assert same["p2"]["ate_rmse_m"] == pytest.approx(fieldloc_["p2"]["ate_rmse_m"], rel=1e-9)
    assert result["variants"]["wide"]["p1"]["median_trans_m"] != fieldloc_["p1"]["median_trans_m"]
    assert fieldloc_["p1"]["fallbacks"] == 0  # real scans on a real map: every match refined on the surfaces


def test_a_malformed_variant_is_one_line(kitti12):
    run = fieldloc("bench", kitti12, "--peers", "", "--variant", "no-config-here")
    assert run.returncode == 2 and "VARIANT_INVALID" in run.stderr and len(run.stderr.strip().splitlines()) == 1
