"""The robot-side import: the client module (class Client) and the codecs load numpy, zenoh and the CDR codec only,
none of the heavy modules of the localiser, in under 0.5 s."""

import json
import statistics
import subprocess
import sys

import pytest

HEAVY = ("open3d", "gtsam", "numba", "dask", "distributed")
PROBE = """
import json, sys, time
wall, cpu = time.perf_counter(), time.process_time()
import fieldloc.service.transport.client, fieldloc.service.transport.codecs
wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
print(json.dumps({"wall": wall, "cpu": cpu, "heavy": sorted({m.split(".")[0] for m in sys.modules} & set(%r))}))
""" % (HEAVY,)


def _import_once() -> dict:
    """A fresh interpreter importing the client and the codecs: the seconds it took and the heavy modules loaded."""
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


@pytest.mark.slow  # fresh interpreters
def test_client_and_codecs_import_without_heavy_modules_in_under_half_a_second():
    runs = [_import_once() for _ in range(3)]
    assert all(r["heavy"] == [] for r in runs), runs
    cpu, wall = (statistics.median(r[k] for r in runs) for k in ("cpu", "wall"))
    print(f"client + codecs import: median {cpu:.3f} s CPU, {wall:.3f} s wall")
    # the importing process's own seconds: on a shared machine the wall clock also counts other processes' turns
    assert cpu < 0.5


def test_matching_exports_still_import_by_name():
    from fieldloc.matching import FieldlocError, Localizer, ScanMatcher, kernels

    assert Localizer.__module__ == "fieldloc.matching.localizer" and ScanMatcher.__name__ == "ScanMatcher"
    assert FieldlocError.__module__ == "fieldloc.matching.errors" and kernels.__name__ == "fieldloc.matching.kernels"
