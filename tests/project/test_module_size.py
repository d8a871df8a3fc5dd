"""No module of the library is over 500 lines without a stated reason (docs/ARCHITECTURE.md).

A module longer than ``LIMIT`` lines says why in a comment of its own, near its top, that starts
``# Over 500 lines:`` and gives the reason (one idea that does not split well, a reference table, ...).
The command line's modules count too; tests and benchmarks do not.
"""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
LAYERS = ("models", "estimator", "twin", "hardware", "lab")
LIMIT = 500
MARK = "# Over 500 lines:"
HEAD = 120          # the reason is stated within the module's first lines, where a reader meets it


def library_modules() -> list[Path]:
    return sorted(p for layer in LAYERS for p in (ROOT / layer).rglob("*.py") if "__pycache__" not in p.parts)


def stated_reason(text: str) -> str | None:
    """The reason a module gives for its length, or None: the text after ``MARK`` in its first lines."""
    for line in text.splitlines()[:HEAD]:
        stripped = line.strip()
        if stripped.startswith(MARK):
            reason = stripped[len(MARK):].strip()
            return reason or None
    return None


def test_the_rule_reads_a_reason_and_refuses_an_empty_one():
    assert stated_reason('"""doc"""\n\n# Over 500 lines: one environment and its spaces\nimport os\n') \
        == "one environment and its spaces"
    assert stated_reason("# Over 500 lines:\nimport os\n") is None
    assert stated_reason("import os\n" * HEAD + "# Over 500 lines: too late to be seen\n") is None


def test_the_library_is_found():
    names = {p.relative_to(ROOT).as_posix() for p in library_modules()}
    assert {"estimator/image.py", "twin/field.py", "lab/cli.py", "models/scene.py"} <= names


def test_a_long_module_says_why():
    long = []
    for path in library_modules():
        text = path.read_text(encoding="utf-8")
        n = len(text.splitlines())
        if n > LIMIT and not stated_reason(text):
            long.append(f"{path.relative_to(ROOT)} ({n} lines)")
    assert not long, (f"over {LIMIT} lines with no reason stated: {', '.join(long)}; split it, or say why near "
                      f"its top in a comment '{MARK} ...'")
