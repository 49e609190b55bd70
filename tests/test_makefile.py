"""The Makefile's install step, read through ``make -n`` (a dry run: nothing is installed)."""

import shlex
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="needs GNU make")


def _torch_install_args(tmp_path: Path, *overrides: str) -> list[str]:
    venv = tmp_path / "venv"
    out = subprocess.run(
        ["make", "-n", "-B", "-C", str(ROOT), f"VENV={venv}", *overrides, f"{venv}/bin/.installed"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    lines = [shlex.split(line) for line in out.splitlines() if line.strip()]
    torch_lines = [args for args in lines if args[0].endswith("/pip") and any(a.startswith("torch") for a in args)]
    assert len(torch_lines) == 1, out
    return torch_lines[0][1:]


def test_the_default_install_pins_the_torch_build_ci_uses(tmp_path):
    assert _torch_install_args(tmp_path) == ["install", "--quiet", "torch==2.13.0"]


def test_a_torch_requirement_with_operators_reaches_pip_as_one_requirement(tmp_path):
    args = _torch_install_args(tmp_path, "TORCH=torch>=2.11,<3")
    assert args == ["install", "--quiet", "torch>=2.11,<3"]


def test_torch_index_gives_pip_an_index_url_for_torch_alone(tmp_path):
    # The README's example: the requirement and the index are separate variables, so pip gets a valid requirement
    # and a real option (one quoted string "torch --index-url URL" is an invalid requirement to pip).
    args = _torch_install_args(tmp_path, "TORCH=torch>=2.11", "TORCH_INDEX=https://download.pytorch.org/whl/cpu")
    assert args == ["install", "--quiet", "torch>=2.11", "--index-url", "https://download.pytorch.org/whl/cpu"]
    readme = (ROOT / "README.md").read_text()
    assert 'make demo TORCH="torch>=2.11" TORCH_INDEX=https://download.pytorch.org/whl/cpu' in readme
