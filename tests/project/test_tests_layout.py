"""The tests mirror the packages (docs/ARCHITECTURE.md, "Tests"): every test module sits in the folder
of the package its code is chiefly about, none at the top of ``tests/``, each folder a package (so two
folders may each hold a ``test_config.py``)."""

from pathlib import Path

TESTS = Path(__file__).resolve().parents[1]
FOLDERS = ("models", "estimator", "twin", "hardware", "lab", "project")


def misplaced(tests: Path = TESTS) -> list[str]:
    """One line per test module or folder that breaks the layout, naming it and where it goes."""
    out = [f"tests/{p.name}: move it into tests/<package>/ ({', '.join(FOLDERS)}; docs/ARCHITECTURE.md)"
           for p in sorted(tests.glob("test_*.py"))]
    for p in sorted(tests.glob("*/**/test_*.py")):
        folder = p.relative_to(tests).parts[0]
        if folder not in FOLDERS:
            out.append(f"tests/{p.relative_to(tests).as_posix()}: tests/{folder}/ is not a package's "
                       f"folder ({', '.join(FOLDERS)})")
    for folder in FOLDERS:
        if not (tests / folder / "__init__.py").is_file():
            out.append(f"tests/{folder}/__init__.py is missing (test modules of the same name would clash)")
    return out


def test_no_test_module_at_the_top_and_every_folder_a_package():
    assert misplaced() == []


def test_the_check_names_a_module_left_at_the_top(tmp_path):
    for folder in FOLDERS:
        (tmp_path / folder).mkdir()
        (tmp_path / folder / "__init__.py").write_text("")
    assert misplaced(tmp_path) == []
    (tmp_path / "test_new_feature.py").write_text("")
    (tmp_path / "misc").mkdir()
    (tmp_path / "misc" / "test_other.py").write_text("")
    (tmp_path / "twin" / "__init__.py").unlink()
    problems = misplaced(tmp_path)
    assert len(problems) == 3
    assert problems[0].startswith("tests/test_new_feature.py: move it into tests/<package>/")
    assert problems[1].startswith("tests/misc/test_other.py: tests/misc/ is not a package's folder")
    assert problems[2] == "tests/twin/__init__.py is missing (test modules of the same name would clash)"


def test_every_folder_holds_tests():
    for folder in FOLDERS:
        assert list((TESTS / folder).glob("test_*.py")), f"tests/{folder}/ holds no test module"
