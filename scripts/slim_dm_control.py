"""A dm_control wheel with only what ``dm_control.suite`` and shimmy need (56 MB -> 15 MB).

    python scripts/slim_dm_control.py dm_control-1.0.52-py3-none-any.whl OUT_DIR
    python scripts/slim_dm_control.py --installed OUT_DIR      # from the dm_control installed here

The suite imports ``dm_control._render``, ``mujoco``, ``rl``, ``suite`` and ``utils`` (checked by loading every
task of ``dm_control.suite``), and what importing shimmy imports (``composer``, ``mjcf``, ``manipulation``,
``entities``); ``locomotion`` (shimmy skips it when missing), ``viewer``, ``blender`` and the rest (83 MB of
locomotion assets among them) are left out, and so is the requirement on ``labmaze`` (locomotion's mazes).
``scripts/gpu_bundle.sh`` puts the slim wheel in its wheelhouse.
"""

from __future__ import annotations

import argparse
import base64
import hashlib
import importlib.metadata
import zipfile
from pathlib import Path

#: What dm_control.suite needs, and what importing shimmy imports (composer, mjcf; manipulation and entities,
#: whose tasks it registers), as path prefixes inside the wheel.
KEEP = ("dm_control/__init__.py", "dm_control/_render/", "dm_control/mujoco/", "dm_control/rl/",
        "dm_control/suite/", "dm_control/utils/", "dm_control/composer/", "dm_control/mjcf/",
        "dm_control/manipulation/", "dm_control/entities/")
#: Requirements only the parts left out have.
DROPPED_REQUIREMENTS = ("labmaze",)


def _record_line(name: str, data: bytes) -> str:
    digest = base64.urlsafe_b64encode(hashlib.sha256(data).digest()).rstrip(b"=").decode()
    return f"{name},sha256={digest},{len(data)}"


def slim(files: dict[str, bytes], out_dir: Path) -> Path:
    """Write the slim wheel of a dm_control wheel's ``files`` (name -> bytes) into ``out_dir``."""
    dist_info = next(name.split("/")[0] for name in files if name.endswith(".dist-info/METADATA"))
    version = dist_info.removeprefix("dm_control-").removesuffix(".dist-info")
    kept: dict[str, bytes] = {}
    for name, data in files.items():
        if name.startswith(KEEP) or (name.startswith(dist_info + "/") and not name.endswith("/RECORD")):
            if name == f"{dist_info}/METADATA":
                lines = [line for line in data.decode().splitlines()
                         if not line.startswith(tuple(f"Requires-Dist: {r}" for r in DROPPED_REQUIREMENTS))]
                data = ("\n".join(lines) + "\n").encode()
            kept[name] = data
    record = f"{dist_info}/RECORD"
    lines = [_record_line(name, data) for name, data in sorted(kept.items())] + [f"{record},,"]
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"dm_control-{version}-py3-none-any.whl"
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as wheel:
        for name, data in sorted(kept.items()):
            wheel.writestr(zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0)), data,
                           compress_type=zipfile.ZIP_DEFLATED)
        wheel.writestr(zipfile.ZipInfo(record, date_time=(1980, 1, 1, 0, 0, 0)), "\n".join(lines) + "\n")
    return path


def wheel_files(path: Path) -> dict[str, bytes]:
    with zipfile.ZipFile(path) as wheel:
        return {name: wheel.read(name) for name in wheel.namelist() if not name.endswith("/")}


def installed_files() -> dict[str, bytes]:
    """The files of the installed dm_control distribution, as its wheel would name them."""
    dist = importlib.metadata.distribution("dm_control")
    files = {}
    for entry in dist.files or []:
        name = str(entry)
        if name.startswith(("dm_control/", "dm_control-")) and "__pycache__" not in name:
            files[name] = Path(dist.locate_file(entry)).read_bytes()
    return files


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("wheel", nargs="?", type=Path, help="a dm_control wheel")
    parser.add_argument("out_dir", type=Path)
    parser.add_argument("--installed", action="store_true", help="slim the installed dm_control instead")
    args = parser.parse_args()
    if args.installed == (args.wheel is not None):
        parser.error("pass a dm_control wheel or --installed")
    path = slim(installed_files() if args.installed else wheel_files(args.wheel), args.out_dir)
    print(f"{path} ({path.stat().st_size / 2**20:.1f} MiB)")


if __name__ == "__main__":
    main()

