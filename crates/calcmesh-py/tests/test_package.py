"""The package as installed: imports cleanly, the README's example runs as written."""

import re
import subprocess
import sys
from pathlib import Path

import calcmesh

HERE = Path(__file__).resolve().parent


def test_import_prints_no_warning_even_with_warnings_as_errors():
    p = subprocess.run([sys.executable, "-W", "error", "-c", "import calcmesh, numpy"], capture_output=True, text=True)
    assert p.returncode == 0 and p.stderr == "", p.stderr


def test_the_stub_and_py_typed_ship_with_the_package():
    pkg = Path(calcmesh.__file__).parent
    assert (pkg / "py.typed").is_file() and (pkg / "__init__.pyi").is_file()
    stub = (pkg / "__init__.pyi").read_text()
    for name in calcmesh.__all__:
        assert re.search(rf"^(class|def) {name}\b", stub, re.M), f"{name} missing from the stub"


def test_every_public_name_has_a_docstring():
    for name in calcmesh.__all__:
        assert (getattr(calcmesh, name).__doc__ or "").strip(), name


def _python_blocks(path: Path):
    return re.findall(r"```python\n(.*?)```", path.read_text(), re.S)


def test_the_readme_example_runs_as_written_and_prints_true(tmp_path):
    blocks = _python_blocks(HERE.parent / "README.md")
    assert blocks, "the README has a python example"
    p = subprocess.run([sys.executable, "-c", blocks[0]], capture_output=True, text=True, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip().splitlines()[-1] == "True", p.stdout
