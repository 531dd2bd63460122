"""The test tiers (tests/conftest.py): a test that opens Zenoh or starts a process must be marked slow, so that
`pytest -m "not slow"` stays the quick loop; the guard stops it before anything is opened or started."""

import multiprocessing
import subprocess
import sys

import pytest
import zenoh


def test_an_unmarked_test_cannot_open_zenoh_or_start_a_process():
    with pytest.raises(pytest.fail.Exception, match="test_tiers.py::.* opens a Zenoh session: mark it "
                                                    "@pytest.mark.slow"):
        zenoh.open(zenoh.Config())
    with pytest.raises(pytest.fail.Exception, match="starts a process: mark it @pytest.mark.slow"):
        subprocess.run([sys.executable, "-c", "pass"])
    with pytest.raises(pytest.fail.Exception, match="starts a process"):
        multiprocessing.get_context("spawn").Process(target=print).start()


@pytest.mark.slow
def test_a_slow_test_may_start_a_process():
    assert subprocess.run([sys.executable, "-c", "pass"]).returncode == 0
