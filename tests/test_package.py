"""The package as a user installs it: the wheel and sdist build and pass ``twine check``, and the
wheel, installed into a fresh virtual environment, imports, runs ``depth-recipes list`` and the
README's first example (from the installed files, not this checkout)."""

from __future__ import annotations

import re
import subprocess
import sys
import sysconfig
import tarfile
import venv
import zipfile
from pathlib import Path

import pytest

pytestmark = pytest.mark.xdist_group("package")  # its module fixture is built once: one worker runs it

ROOT = Path(__file__).resolve().parents[1]

pytest.importorskip("build")
pytest.importorskip("twine")


@pytest.fixture(scope="module")
def dist(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("dist")
    subprocess.run([sys.executable, "-m", "build", "--sdist", "--wheel", "--outdir", str(out), str(ROOT)],
                   check=True, capture_output=True, text=True, timeout=600)
    return out


@pytest.mark.slow
def test_the_wheel_and_sdist_pass_twine_check_and_hold_what_they_need(dist):
    [sdist_file], [wheel_file] = dist.glob("*.tar.gz"), dist.glob("*.whl")
    done = subprocess.run([sys.executable, "-m", "twine", "check", "--strict", str(sdist_file), str(wheel_file)],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr
    wheel = zipfile.ZipFile(wheel_file).namelist()
    assert "reptile_opt/py.typed" in wheel and any(n.endswith("licenses/LICENSE") for n in wheel)
    assert "depth_recipes/cli.py" in wheel and not any(n.startswith("tests/") for n in wheel)
    sdist = tarfile.open(sdist_file).getnames()
    for member in ("LICENSE", "CITATION.cff", "tests/test_package.py", "docs/index.md", "examples/grids",
                   "reptile_opt/py.typed"):
        assert any(n.split("/", 1)[1].startswith(member) for n in sdist if "/" in n), member


@pytest.mark.slow
def test_the_installed_wheel_imports_and_runs_the_readme_example(dist, tmp_path):
    env = tmp_path / "venv"
    venv.create(env, with_pip=True)
    python = env / "bin" / "python"
    site = Path(subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               capture_output=True, text=True, check=True).stdout.strip())
    # torch and the other dependencies from this environment (a path line: its .pth files, the
    # editable install of this checkout among them, are not run), the package from the wheel.
    (site / "dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    [wheel] = dist.glob("*.whl")
    subprocess.run([str(python), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheel)],
                   check=True, capture_output=True, text=True, timeout=300)

    def run(*args: str) -> str:
        done = subprocess.run([*args], capture_output=True, text=True, cwd=tmp_path, timeout=300)
        assert done.returncode == 0, done.stdout + done.stderr
        return done.stdout

    where = run(str(python), "-c", "import reptile_opt, depth_recipes; print(reptile_opt.__file__, "
                                   "depth_recipes.__file__, reptile_opt.__version__)")
    assert where.count(str(site)) == 2, where
    assert "supervised" in run(str(env / "bin" / "depth-recipes"), "list")
    readme = (ROOT / "README.md").read_text()
    # the first complete example (the first screen's snippet is three lines of the reader's loop)
    example = next(block for block in re.findall(r"```python\n(.*?)```", readme, flags=re.S)
                   if "loss before" in block)
    out = run(str(python), "-c", example)
    assert "loss before" in out and "loss after" in out
