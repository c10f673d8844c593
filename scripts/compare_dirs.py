"""Compare two output directories file by file (sha256), to show that a change keeps a
build's or an export's outputs byte-identical.

    python scripts/compare_dirs.py BEFORE AFTER [--rename OLD=NEW ...]

Prints how many files are identical, and each file that differs, is only in one of them,
or (with ``--rename``, a path prefix renamed between the two) moved. Exits 1 when any file
differs or is missing, else 0. Files that hold wall-clock times (the manifest's timings,
a job's ``job.json``, the report) differ between any two builds: read the list.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path


def hashes(root: Path) -> dict[str, str]:
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name != "build.lock"
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("before", type=Path)
    ap.add_argument("after", type=Path)
    ap.add_argument("--rename", action="append", default=[], metavar="OLD=NEW")
    args = ap.parse_args(argv)
    a, b = hashes(args.before), hashes(args.after)
    for rule in args.rename:
        old, new = rule.split("=", 1)
        a = {new + k[len(old) :] if k.startswith(old) else k: v for k, v in a.items()}
    same = sorted(k for k in a if b.get(k) == a[k])
    differ = sorted(k for k in a if k in b and b[k] != a[k])
    only_a, only_b = sorted(set(a) - set(b)), sorted(set(b) - set(a))
    print(f"{len(same)} of {len(set(a) | set(b))} files identical")
    for label, keys in (("differs", differ), ("only before", only_a), ("only after", only_b)):
        for k in keys:
            print(f"  {label}: {k}")
    return 1 if differ or only_a or only_b else 0


if __name__ == "__main__":
    sys.exit(main())
