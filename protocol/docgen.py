"""The generated tables of the docs: message schemas, error codes, frameworks, tuning keys.

Markdown files mark each generated block as

    <!-- generated:NAME -->
    ...table...
    <!-- /generated -->

and ``python -m uwb_ibe.protocol.docgen FILE ...`` rewrites every block from its source (the schemas in
``uwb_ibe.protocol.messages``, the registry in ``uwb_ibe.protocol.frameworks``, the tuning classes in
``uwb_ibe.protocol.tuning``); ``--check`` only reports stale blocks (exit 1). A test runs the check on
the repository's docs, so a table can never drift from the code.
"""
from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from uwb_ibe.protocol.frameworks import FRAMEWORKS, framework_table
from uwb_ibe.protocol.limits import limits_table
from uwb_ibe.protocol.messages import ERROR_CODES, SCHEMAS, schema_table
from uwb_ibe.protocol.tuning import tuning_table

__all__ = ["blocks", "render", "main"]

_BLOCK = re.compile(r"(<!-- generated:(?P<name>[\w-]+) -->\n)(?P<body>.*?)(<!-- /generated -->)", re.S)


def blocks() -> dict:
    """name → markdown of every generated block."""
    out = {f"schema-{mtype}": schema_table(mtype) for mtype in SCHEMAS}
    out["error-codes"] = "\n".join(["| code | meaning |", "|---|---|"]
                                   + [f"| `{code}` | {meaning} |" for code, meaning in ERROR_CODES.items()])
    out["limits"] = limits_table()
    out["frameworks"] = framework_table()
    out["tuning"] = tuning_table({name: f.tuning for name, f in FRAMEWORKS.items() if f.tuning is not None})
    return out


def render(text: str) -> str:
    """``text`` with every generated block rewritten; ValueError for an unknown block name."""
    table = blocks()

    def sub(m):
        name = m.group("name")
        if name not in table:
            raise ValueError(f"unknown generated block {name!r} (known: {', '.join(table)})")
        return m.group(1) + table[name] + "\n" + m.group(4)

    return _BLOCK.sub(sub, text)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("files", nargs="+", type=Path)
    ap.add_argument("--check", action="store_true", help="report stale files, change nothing (exit 1 if any)")
    args = ap.parse_args(argv)
    stale = []
    for f in args.files:
        text = f.read_text()
        new = render(text)
        if new != text:
            stale.append(f)
            if not args.check:
                f.write_text(new)
    for f in stale:
        print(f"{f}: {'stale' if args.check else 'rewritten'}")
    return 1 if (stale and args.check) else 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
