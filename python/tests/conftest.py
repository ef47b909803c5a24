"""What the tests share: the CLI binary they compare against."""

import os
import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def cli():
    """The CLI binary: $ASOLV_BIN (CI sets it, and then it must exist), else the release build
    of this checkout, else `asolv` on PATH; a test that needs it is skipped without one."""
    named = os.environ.get("ASOLV_BIN")
    if named:
        assert Path(named).is_file(), f"ASOLV_BIN={named} does not exist"
        return named
    built = REPO / "target" / "release" / "asolv"
    if built.is_file():
        return str(built)
    found = shutil.which("asolv")
    if found is None:
        pytest.skip("no asolv CLI built (cargo build --release -p asolv) and ASOLV_BIN unset")
    return found
