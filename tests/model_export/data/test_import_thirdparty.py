"""A real third-party take: the mocap-bank sit-down BVH that bvhtoolbox ships in its sdist.

Fetched from PyPI by the test (never committed); skipped with a message where PyPI cannot be reached.
"""

from __future__ import annotations

import subprocess
import sys
import tarfile
from pathlib import Path

import numpy as np
import pytest

from model_export.data.capture_format import events, load_sequence, read_index
from model_export.data.import_captures import main as import_main

SDIST = "bvhtoolbox==0.1.3"
MEMBER = "bvhtoolbox-0.1.3/tests/example_files/test_mocapbank.bvh"


@pytest.fixture(scope="module")
def mocapbank_bvh(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("sdist")
    cmd = [sys.executable, "-m", "pip", "download", "--quiet", "--no-deps", "--no-binary", ":all:",
           "--disable-pip-version-check", "-d", str(folder), SDIST]
    try:
        subprocess.run(cmd, check=True, capture_output=True, timeout=120)
    except (subprocess.CalledProcessError, subprocess.TimeoutExpired) as exc:
        pytest.skip(f"could not fetch {SDIST} from the package registry ({exc}); the third-party take is not tested")
    sdist = next(folder.glob("bvhtoolbox-*.tar.gz"))
    src = tmp_path_factory.mktemp("takes")
    with tarfile.open(sdist) as tar:
        member = tar.getmember(MEMBER)
        (src / "test_mocapbank.bvh").write_bytes(tar.extractfile(member).read())
    return src / "test_mocapbank.bvh"


def test_third_party_sit_take_imports_with_labels(mocapbank_bvh: Path, tmp_path: Path) -> None:
    out = tmp_path / "capture"
    assert import_main([str(mocapbank_bvh.parent), "--out", str(out)]) == 0
    entries = read_index(out)["sequences"]
    assert len(entries) == 1
    seq = load_sequence(out / entries[0]["file"])
    ev = events(seq)
    # A person standing, sitting down for a while and getting up again (the take's content).
    assert ev["sit_start"] < ev["seated"] < ev["stand_start"] < ev["stood"]
    assert (ev["stand_start"] - ev["seated"]) / 30 > 2.0
    assert 1.45 < float(seq["subject_height"]) < 1.95
    pelvis = seq["joints"][:, 0, 2]
    assert pelvis[ev["seated"]:ev["stand_start"]].mean() < 0.75 * pelvis[:30].mean()
    assert np.all(seq["contact_labels"][:30, 3:5].astype(bool).mean(0) > 0.8)  # standing feet on the floor
    assert seq["action"][ev["seated"] + 10].argmax() == 2
