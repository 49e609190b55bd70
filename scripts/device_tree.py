"""What a device call would carry from this checkout, and how to make it fit.

A call to the GPU machines sends the checkout's tracked files, its untracked files that git does not ignore and
the paths it names in ``carry``: 64 MiB in all. This repository's tracked files are over that (``models/`` holds
the shipped encoders and agents), so a call is refused until ``models/``, which no device run needs, stays behind::

    python scripts/device_tree.py size --carry .whl            # what would travel, and whether it fits
    python scripts/device_tree.py hide models                  # untrack models/ in the index, ignore it locally
    # ... the device calls (scripts/paper_scale.sh; docs/gpu.md) ...
    python scripts/device_tree.py restore                      # track it again: the index as it was

``hide`` changes the index only (``git rm -r --cached``: the files stay on disk), ignores the paths in
``.git/info/exclude`` and, where there is no pre-commit hook, installs one that refuses every commit until
``restore``; it refuses while anything else is staged or something is hidden already. ``restore`` undoes all three
(and says how to recover where a commit was made in between anyway). Nothing is committed either way. Run them in
the session's own checkout: that is what a device call sends.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from collections.abc import Iterable
from pathlib import Path

#: The device's limit on what one call carries (tracked, untracked-not-ignored and carried files).
LIMIT_BYTES = 64 << 20
#: The comment line before each pattern ``hide`` adds to ``.git/info/exclude`` (git has no trailing comments).
MARK = "# device_tree.py hide:"


def git(root: Path, *args: str) -> str:
    return subprocess.run(["git", "-C", str(root), *args], check=True, capture_output=True, text=True).stdout


def travelling(root: Path, carry: Iterable[str] = (), without: Iterable[str] = ()) -> dict[str, int]:
    """Bytes per travelling file (relative path): tracked and untracked-not-ignored files, then every file under
    the ``carry`` paths; ``without`` leaves out paths (and what is under them), as ``hide`` would."""
    names = git(root, "ls-files", "-z", "--cached", "--others", "--exclude-standard").split("\0")
    skip = tuple(p.rstrip("/") for p in without)
    sizes = {}
    for name in filter(None, names):
        path = root / name
        if path.is_file() and not path.is_symlink() and not any(name == s or name.startswith(s + "/") for s in skip):
            sizes[name] = path.stat().st_size
    for extra in carry:
        base = root / extra
        if not base.exists():
            raise SystemExit(f"--carry {extra}: {base} does not exist.")
        for path in [base] if base.is_file() else sorted(base.rglob("*")):
            if path.is_file():
                sizes[str(path.relative_to(root))] = path.stat().st_size
    return sizes


def _git_path(root: Path, name: str) -> Path:
    """A file of the repository's git directory (shared by its worktrees), e.g. ``info/exclude``."""
    return (root / git(root, "rev-parse", "--git-path", name).strip()).resolve()


def _exclude_lines(root: Path) -> list[str]:
    exclude = _git_path(root, "info/exclude")
    return exclude.read_text().splitlines() if exclude.is_file() else []


def hidden(root: Path) -> list[str]:
    """The paths ``hide`` hid (from the patterns it added after its marks)."""
    lines = _exclude_lines(root)
    return [lines[i + 1].strip("/") for i, line in enumerate(lines[:-1]) if line == MARK]


#: A pre-commit hook ``hide`` installs (where there is none) so that nothing is committed while paths are hidden.
HOOK = f"""#!/bin/sh
{MARK}
echo "Paths are hidden for a device call (scripts/device_tree.py): run 'python scripts/device_tree.py restore' \\
before committing, or the commit deletes them." >&2
exit 1
"""


def hide(root: Path, paths: list[str]) -> None:
    """Untrack ``paths`` in the index and ignore them locally; every check first, so that a refusal changes
    nothing."""
    paths = [Path(p).as_posix().strip("/").removeprefix("./") for p in paths]
    if hidden(root):
        raise SystemExit(f"Already hidden: {', '.join(hidden(root))}. Run `python scripts/device_tree.py restore` "
                         "first.")
    staged = git(root, "diff", "--cached", "--name-only").split()
    if staged:
        raise SystemExit(f"Staged changes ({', '.join(staged[:3])}...): unstage them (git restore --staged) or "
                         "commit them first, so that nothing is committed together with the hidden paths.")
    for path in paths:
        if not git(root, "ls-files", "--", path).strip():
            raise SystemExit(f"{path} holds no tracked file: nothing to hide.")
    hook = _git_path(root, "hooks/pre-commit")
    if not hook.exists():
        hook.parent.mkdir(parents=True, exist_ok=True)
        hook.write_text(HOOK)
        hook.chmod(0o755)
    exclude = _git_path(root, "info/exclude")
    exclude.parent.mkdir(parents=True, exist_ok=True)
    lines = _exclude_lines(root)
    for path in paths:
        lines += [MARK, f"/{path}/"]
        exclude.write_text("\n".join(lines) + "\n")  # marked before the index changes: restore finds it
        git(root, "rm", "-r", "-q", "--cached", "--", path)


def restore(root: Path) -> list[str]:
    """Track the hidden paths again (the index as HEAD has them) and drop the marks and the hook; says so where a
    commit made in between deleted them."""
    paths = hidden(root)
    for path in paths:
        if not git(root, "ls-tree", "-r", "--name-only", "HEAD", "--", path).strip():
            raise SystemExit(f"HEAD holds no {path}: a commit made while it was hidden deleted it. Bring it back "
                             f"with `git checkout HEAD~1 -- {path}` (the commit before), then run restore again.")
    if paths:
        git(root, "reset", "-q", "--", *paths)
    lines = _exclude_lines(root)
    marks = {i for i, line in enumerate(lines) if line == MARK}
    if marks:
        kept = [line for i, line in enumerate(lines) if i not in marks and i - 1 not in marks]
        _git_path(root, "info/exclude").write_text("\n".join(kept) + ("\n" if kept else ""))
    hook = _git_path(root, "hooks/pre-commit")
    if hook.is_file() and MARK in hook.read_text():
        hook.unlink()
    return paths


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, default=Path(__file__).resolve().parents[1])
    commands = parser.add_subparsers(dest="command", required=True)
    size = commands.add_parser("size", help="what would travel, and whether it fits in 64 MiB")
    size.add_argument("--carry", action="append", default=[], help="a path the call carries (repeatable)")
    size.add_argument("--without", action="append", default=[], help="count as if hidden (repeatable)")
    commands.add_parser("hide", help="untrack paths in the index and ignore them locally").add_argument(
        "paths", nargs="+")
    commands.add_parser("restore", help="track the hidden paths again")
    args = parser.parse_args(argv)
    root = args.root.resolve()
    if args.command == "size":
        sizes = travelling(root, args.carry, args.without)
        total = sum(sizes.values())
        tops: dict[str, int] = {}
        for name, n in sizes.items():
            tops[name.split("/")[0]] = tops.get(name.split("/")[0], 0) + n
        for top, n in sorted(tops.items(), key=lambda kv: -kv[1])[:8]:
            print(f"{n / 2**20:8.1f} MiB  {top}")
        fits = total <= LIMIT_BYTES
        print(f"{total / 2**20:8.1f} MiB in all ({len(sizes)} files): "
              + ("fits in 64 MiB" if fits else "over 64 MiB; hide what no device run needs (hide models)"))
        sys.exit(0 if fits else 1)
    if args.command == "hide":
        hide(root, args.paths)
        print(f"hidden: {', '.join(args.paths)} (restore with: python scripts/device_tree.py restore)")
    else:
        print(f"restored: {', '.join(restore(root)) or 'nothing was hidden'}")


if __name__ == "__main__":
    main()
