"""Source style rules that ruff does not check: no formatter opt-outs, short kernel signatures."""

from __future__ import annotations

import ast
import io
import re
import tokenize
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "src" / "stigmarl"
CHECKED = [ROOT / d for d in ("src", "tests", "benchmarks", "docs", "examples")]
MAX_KERNEL_PARAMS = 10
_SKIP = re.compile(r"#\s*fmt:\s*skip\b")


def _sources(roots: list[Path]) -> list[Path]:
    return sorted(p for root in roots for p in root.rglob("*.py"))


def _is_njit(decorator: ast.expr) -> bool:
    """``@njit``, ``@numba.njit``, and either called with options."""
    if isinstance(decorator, ast.Call):
        decorator = decorator.func
    if isinstance(decorator, ast.Name):
        return decorator.id == "njit"
    return (
        isinstance(decorator, ast.Attribute)
        and decorator.attr == "njit"
        and isinstance(decorator.value, ast.Name)
        and decorator.value.id == "numba"
    )


def _n_params(args: ast.arguments) -> int:
    named = len(args.posonlyargs) + len(args.args) + len(args.kwonlyargs)
    return named + (args.vararg is not None) + (args.kwarg is not None)


def test_style_helpers() -> None:
    tree = ast.parse(
        "@njit\ndef a(x, y, *z, k=1, **w): pass\n@numba.njit(cache=True)\ndef b(): pass"
    )
    a, b = tree.body
    assert _is_njit(a.decorator_list[0]) and _is_njit(b.decorator_list[0])
    assert not _is_njit(ast.parse("@other.njit\ndef c(): pass").body[0].decorator_list[0])
    assert _n_params(a.args) == 5 and _n_params(b.args) == 0
    assert _SKIP.search("x = 1  # fmt" + ": skip") and not _SKIP.search("# fmt: off")


def test_no_fmt_skip_comments() -> None:
    found = []
    for path in _sources(CHECKED):
        tokens = tokenize.generate_tokens(io.StringIO(path.read_text()).readline)
        found += [
            f"{path.relative_to(ROOT)}:{tok.start[0]}"
            for tok in tokens
            if tok.type == tokenize.COMMENT and _SKIP.search(tok.string)
        ]
    assert found == []


def test_kernel_signatures_are_short() -> None:
    long = []
    for path in _sources([PACKAGE]):
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if (
                isinstance(node, ast.FunctionDef)
                and any(_is_njit(d) for d in node.decorator_list)
                and _n_params(node.args) > MAX_KERNEL_PARAMS
            ):
                long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name}")
    assert long == []
