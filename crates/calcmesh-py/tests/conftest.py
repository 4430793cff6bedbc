"""Fixtures of the calcmesh Python tests: the command-line binary to compare with, and
one phantom written to files (shared by the module's tests: each run costs seconds)."""

import os
import shutil
import subprocess
from pathlib import Path

import pytest

import calcmesh

REPO = Path(__file__).resolve().parents[3]


def _cli_candidates():
    if os.environ.get("CALCMESH_CLI"):
        yield Path(os.environ["CALCMESH_CLI"])
    targets = [Path(os.environ["CARGO_TARGET_DIR"])] if os.environ.get("CARGO_TARGET_DIR") else []
    targets.append(REPO / "target")
    for t in targets:
        for profile in ("release", "debug"):
            yield t / profile / "calcmesh"
    found = shutil.which("calcmesh")
    if found:
        yield Path(found)


@pytest.fixture(scope="session")
def cli():
    """The `calcmesh` binary: $CALCMESH_CLI, else one built in the target folder, else on
    PATH. CI sets CALCMESH_REQUIRE_CLI=1, where a missing binary fails the tests."""
    for c in _cli_candidates():
        if c.is_file() and os.access(c, os.X_OK):
            return c
    message = "no calcmesh binary: set CALCMESH_CLI or build it (cargo build --release -p calcmesh)"
    if os.environ.get("CALCMESH_REQUIRE_CLI") == "1":
        pytest.fail(message)
    pytest.skip(message)


@pytest.fixture(scope="session")
def phantom():
    """The default phantom (the demo's)."""
    return calcmesh.phantom()


@pytest.fixture(scope="session")
def phantom_files(phantom, tmp_path_factory):
    """The default phantom's files, as `calcmesh phantom` writes them."""
    d = tmp_path_factory.mktemp("phantom")
    phantom.write(d)
    return d


@pytest.fixture(scope="session")
def cli_run(cli, phantom_files, tmp_path_factory):
    """`calcmesh run` on the phantom's files: its output folder."""
    out = tmp_path_factory.mktemp("cli")
    cmd = [str(cli), "-q", "run", "--image", str(phantom_files / "image.nii.gz"),
           "--heart", str(phantom_files / "heart.inp"), "--out", str(out)]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    return out
