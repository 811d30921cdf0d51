"""The layout's rules that no linter states (ARCHITECTURE.md); the import layers themselves are
import-linter contracts (pyproject.toml), checked by `make lint`."""

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCE = ("shared", "scenarios", "server", "client", "deploy")
MAX_FUNCTION_LINES = 60


def test_rendering_a_dataset_imports_no_torch_and_no_model(tmp_path):
    out = tmp_path / "one.mcap"
    code = (
        "import sys\n"
        "from scenarios.cli import main\n"
        "argv = ['render', '--scenario', 'prism-simple', '--scenes', '1', '--views', '1', '--no-demos', '--out', sys.argv[1]]\n"
        "assert main(argv) == 0\n"
        "print(sorted(m for m in sys.modules if m == 'torch' or m.startswith(('shared.nerf', 'shared.grasp'))))\n"
    )
    run = subprocess.run([sys.executable, "-c", code, str(out)], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "[]"
    assert out.is_file()


def _functions(path: Path):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            yield node


def test_no_long_function_without_a_reason():
    """A function over 60 lines must say why in its docstring ("Long because ...")."""
    long = []
    for package in SOURCE:
        for path in sorted((ROOT / package).rglob("*.py")):
            for fn in _functions(path):
                lines = fn.end_lineno - fn.lineno + 1
                if lines > MAX_FUNCTION_LINES and "Long because" not in (ast.get_docstring(fn) or ""):
                    long.append(f"{path.relative_to(ROOT)}:{fn.lineno} {fn.name} ({lines} lines)")
    assert not long, long


def test_the_checker_sees_a_long_function(tmp_path):
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_FUNCTION_LINES))
    path = tmp_path / "m.py"
    path.write_text(f"def f():\n{body}\n")
    (fn,) = _functions(path)
    assert fn.end_lineno - fn.lineno + 1 > MAX_FUNCTION_LINES


def test_every_module_of_shared_lives_in_a_folder_the_layers_name():
    """A module directly in shared/ would fall under no contract; a folder not in the layers list neither."""
    import tomllib

    contracts = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"]
    (layers,) = [c for c in contracts if c["type"] == "layers"]
    named = {m.strip() for row in layers["layers"] for m in row.replace("|", ":").split(":")}
    assert sorted(p.name for p in (ROOT / "shared").glob("*.py")) == ["__init__.py"]
    folders = {f"shared.{p.parent.name}" for p in (ROOT / "shared").glob("*/__init__.py")}
    assert folders <= named, sorted(folders - named)
    assert {"scenarios", "server", "client", "deploy"} <= named
