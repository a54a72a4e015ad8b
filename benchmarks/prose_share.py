"""The share of prose in ``src/lmc_kornia``: docstring and comment lines over non-blank lines.

Issue #28's measure (goal: at most 20 %). A line counts as prose when it lies in a docstring (of a
module, class or function, or a bare string statement such as an attribute docstring) or holds
only a comment. Prints the files with the most prose lines and the total::

    python benchmarks/prose_share.py --top 20
"""

from __future__ import annotations

import argparse
import ast
import io
import tokenize
from pathlib import Path


def prose_lines(path: Path) -> tuple[int, int]:
    """``(prose lines, non-blank lines)`` of one Python file."""
    src = path.read_text()
    lines = src.splitlines()
    nonblank = {i + 1 for i, line in enumerate(lines) if line.strip()}
    prose: set[int] = set()
    for node in ast.walk(ast.parse(src)):
        if (
            isinstance(node, ast.Expr)
            and isinstance(node.value, ast.Constant)
            and isinstance(node.value.value, str)
        ):
            prose |= set(range(node.lineno, (node.end_lineno or node.lineno) + 1))
    for tok in tokenize.generate_tokens(io.StringIO(src).readline):
        if tok.type == tokenize.COMMENT and lines[tok.start[0] - 1].strip().startswith("#"):
            prose.add(tok.start[0])
    return len(prose & nonblank), len(nonblank)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--src", default=str(Path(__file__).resolve().parents[1] / "src" / "lmc_kornia"))
    ap.add_argument("--top", type=int, default=15)
    args = ap.parse_args()
    rows = [(*prose_lines(p), p) for p in sorted(Path(args.src).rglob("*.py"))]
    for prose, total, path in sorted(rows, key=lambda r: -r[0])[: args.top]:
        print(f"{prose:5d} / {total:5d}  {prose / max(total, 1):5.1%}  {path.relative_to(args.src)}")
    prose, total = sum(r[0] for r in rows), sum(r[1] for r in rows)
    print(f"total: {prose} / {total} lines = {prose / total:.1%} prose")


if __name__ == "__main__":
    main()
