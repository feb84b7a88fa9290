#!/usr/bin/env python3
"""Print pip constraints that pin pyproject.toml's dependencies to their declared minimums.

Every ``>=X`` lower bound becomes ``==X``; an ``==X`` pin stays as it is. `make test-min` installs
the package with these as constraints (``pip install -c``), so the tests run against the oldest
releases the project says it supports.

    python .ci/min_requirements.py                 # core dependencies only
    python .ci/min_requirements.py --extra dev     # and the minimums of an extra (repeatable)

A requirement with no lower bound is an error: "the oldest supported release" is undefined for it.
Standard library only (tomllib, Python 3.11+; tomli where it is installed on 3.10).
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

# name, optional [extras], the version specifiers, an optional "; marker"
REQUIREMENT = re.compile(
    r"^\s*(?P<name>[A-Za-z0-9][A-Za-z0-9._-]*)\s*(?:\[[^\]]*\])?\s*(?P<spec>[^;]*?)\s*(?:;(?P<marker>.*))?$"
)
CLAUSE = re.compile(r"^\s*(?P<op>===|==|>=|<=|~=|!=|<|>)\s*(?P<version>[^\s,]+)\s*$")


def minimum(requirement: str) -> str:
    """``name>=X,<Y`` -> ``name==X``; ``name==X`` -> ``name==X`` (markers kept)."""
    match = REQUIREMENT.match(requirement)
    if match is None:
        raise ValueError(f"cannot parse requirement {requirement!r}")
    name, spec, marker = match["name"], match["spec"], match["marker"]
    lower = None
    for clause in filter(None, (c.strip() for c in spec.split(","))):
        parsed = CLAUSE.match(clause)
        if parsed is None:
            raise ValueError(f"cannot parse {clause!r} in {requirement!r}")
        if parsed["op"] in (">=", "==", "===", "~="):
            if lower is not None:
                raise ValueError(f"two lower bounds in {requirement!r}")
            lower = parsed["version"]
    if lower is None:
        raise ValueError(f"{requirement!r} declares no lower bound")
    pinned = f"{name}=={lower}"
    return f"{pinned}; {marker.strip()}" if marker and marker.strip() else pinned


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--pyproject", type=Path, default=Path(__file__).resolve().parent.parent / "pyproject.toml"
    )
    parser.add_argument(
        "--extra", action="append", default=[], help="also pin this extra's minimums"
    )
    args = parser.parse_args(argv)

    project = tomllib.loads(args.pyproject.read_text(encoding="utf-8"))["project"]
    requirements = list(project.get("dependencies", []))
    extras = project.get("optional-dependencies", {})
    for extra in args.extra:
        if extra not in extras:
            parser.error(f"no extra {extra!r} in {args.pyproject} (have: {', '.join(extras)})")
        requirements += extras[extra]
    try:
        lines = [minimum(r) for r in requirements]
    except ValueError as error:
        print(f"min_requirements: {error}", file=sys.stderr)
        return 1
    print(f"# Minimum versions from {args.pyproject.name}; made by .ci/min_requirements.py")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
