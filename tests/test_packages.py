"""The test folders are packages (`__init__.py` in each), so that two test modules of
the same name in different folders collect side by side (`tests.physics.test_x` and
`tests.systems.test_x`, not one `test_x` twice: pytest's "import file mismatch"), and
helpers are shared by package-relative imports (`from .test_identify import ...`)."""

import pathlib
import subprocess
import sys

HERE = pathlib.Path(__file__).resolve().parent


def test_every_test_folder_is_a_package():
    folders = {p.parent for p in HERE.rglob("test_*.py")}
    missing = sorted(str(d.relative_to(HERE.parent)) for d in folders
                     if not (d / "__init__.py").is_file())  # fmt: skip
    assert not missing, f"test folders without __init__.py: {missing}"


def test_same_named_test_modules_in_two_folders_collect(tmp_path):
    # a copy of the layout (conftest and package markers) with one clash
    root = tmp_path / "repo"
    for sub in ("physics", "systems"):
        d = root / "tests" / sub
        d.mkdir(parents=True)
        (d / "__init__.py").write_text((HERE / sub / "__init__.py").read_text())
        (d / "test_same.py").write_text(f"def test_{sub}():\n    assert True\n")
    (root / "tests" / "__init__.py").write_text((HERE / "__init__.py").read_text())
    out = subprocess.run(
        [sys.executable, "-m", "pytest", "--collect-only", "-q", "-p",
         "no:cacheprovider", "tests"],
        cwd=root, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert "2 tests collected" in out.stdout, out.stdout[-2000:] + out.stderr[-2000:]
