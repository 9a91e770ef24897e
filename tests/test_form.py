"""The teaching scripts' form: main blocks that read as Algorithm 1, comments that say why in a phrase, short lines,
and variants that differ only in their reward loss."""
import ast
import glob
import io
import os
import subprocess
import tokenize

import pytest

from conftest import ROOT

VARIANTS = ["rankirl_ml.py", "rankirl_rank.py", "rankirl_ml_rank.py"]


def comment_share(source: str) -> float:
    """Characters of comments and docstrings (module, class, function, and dataclass fields') over all."""
    chars = sum(len(t.string) for t in tokenize.generate_tokens(io.StringIO(source).readline)
                if t.type == tokenize.COMMENT)
    docs = []
    for node in ast.walk(ast.parse(source)):
        body = getattr(node, "body", None)
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef)) and body:
            docs += [body[0]]
        if isinstance(node, ast.ClassDef):
            docs += [b for a, b in zip(body, body[1:]) if isinstance(a, ast.AnnAssign)]
    lines = source.splitlines(keepends=True)
    for d in docs:
        if isinstance(d, ast.Expr) and isinstance(d.value, ast.Constant) and isinstance(d.value.value, str):
            text = "".join(lines[d.lineno - 1 : d.end_lineno])
            chars += len(text) - d.col_offset - (len(lines[d.end_lineno - 1]) - d.end_col_offset)
    return chars / len(source)


@pytest.mark.parametrize("name", VARIANTS + ["world_model.py"])
def test_main_block_and_comment_share(name):
    source = open(os.path.join(ROOT, name)).read()
    lines = source.splitlines()
    main = next(i for i, line in enumerate(lines) if line.startswith('if __name__ == "__main__":'))
    assert len(lines) - main <= 180, f"{name}: the main block has {len(lines) - main} lines"
    assert comment_share(source) <= 0.20, f"{name}: comments and docstrings are {comment_share(source):.1%}"
    assert "onednn" not in source.lower()


def test_comment_share_counts_comments_and_docstrings():
    source = 'def f():\n    """doc"""\n    return 1  # why\n'
    assert comment_share(source) == pytest.approx((len('"""doc"""') + len("# why")) / len(source))


def test_no_line_over_120_characters():
    paths = glob.glob(os.path.join(ROOT, "*.py")) + glob.glob(os.path.join(ROOT, "scripts", "*.py")) + glob.glob(
        os.path.join(ROOT, "tests", "*.py"))
    long = [f"{os.path.relpath(p, ROOT)}:{i}" for p in paths for i, line in enumerate(open(p), 1)
            if len(line.rstrip("\n")) > 120]
    assert not long, long


def test_variants_differ_only_a_little():
    def changed(a, b):
        out = subprocess.run(["diff", a, b], cwd=ROOT, capture_output=True, text=True).stdout
        return sum(line.startswith(("<", ">")) for line in out.splitlines())

    assert changed("rankirl_ml.py", "rankirl_rank.py") <= 120
    assert changed("rankirl_rank.py", "rankirl_ml_rank.py") <= 60
