"""The project installs and tests itself from one package list (issue: foundation)."""

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _packages():
    lines = (ROOT / "debian-packages.txt").read_text().splitlines()
    return [ln.split()[0] for ln in lines if ln.strip() and not ln.lstrip().startswith("#")]


def test_package_list_names_the_runtime():
    pkgs = _packages()
    for name in ("yade", "python3-numpy", "python3-scipy", "python3-skimage", "python3-h5py",
                 "python3-meshio", "python3-numba", "python3-matplotlib", "python3-pytest"):
        assert name in pkgs
    assert len(pkgs) == len(set(pkgs))


def test_every_listed_package_is_installed_here():
    """What setup.sh installs is what the tests run on (dpkg is the judge)."""
    out = subprocess.run(
        ["dpkg-query", "-W", "-f=${Package} ${Status}\n", *_packages()],
        capture_output=True, text=True, check=False,
    ).stdout
    installed = {ln.split()[0] for ln in out.splitlines() if ln.endswith("install ok installed")}
    assert set(_packages()) <= installed


def test_setup_ci_and_docker_read_the_same_list():
    setup = (ROOT / "tools" / "setup.sh").read_text()
    assert "debian-packages.txt" in setup
    ci = (ROOT / ".ci" / "run").read_text()
    assert "bash tools/run_tests.sh" in ci
    tests = (ROOT / "tools" / "run_tests.sh").read_text()
    assert "tools/setup.sh" in tests and "/usr/bin/python3 -m pytest" in tests
    docker = (ROOT / "docker" / "Dockerfile").read_text()
    assert re.search(r"^FROM debian:bookworm", docker, re.M)
    assert "COPY debian-packages.txt" in docker and "bash tools/setup.sh" in docker
    assert "run_main.sh" in docker


def test_readme_gives_the_two_commands():
    readme = (ROOT / "README.md").read_text()
    assert "bash tools/run_main.sh" in readme
    assert "bash tools/run_tests.sh" in readme


def test_setup_is_idempotent_here():
    """On a machine that has everything, setup.sh installs nothing and says so."""
    res = subprocess.run(["bash", str(ROOT / "tools" / "setup.sh")], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "all" in res.stdout and "present" in res.stdout


def test_package_importable_from_repo_root_by_debian_python():
    res = subprocess.run(
        ["/usr/bin/python3", "-c", "import idem_yade, idem_yade.particles.particle; print(idem_yade.__version__)"],
        cwd=ROOT, capture_output=True, text=True,
    )
    assert res.returncode == 0, res.stderr
    assert sys.version_info[:2] == (3, 11)


def test_after_setup_the_package_and_the_command_work_from_any_folder(tmp_path):
    """setup.sh installs idem_yade (editable) for /usr/bin/python3: import and ``idem-yade`` from elsewhere."""
    res = subprocess.run(["bash", str(ROOT / "tools" / "setup.sh")], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "idem_yade install" in res.stdout and res.stderr == ""  # quiet: no pip chatter
    res = subprocess.run(["/usr/bin/python3", "-c", "import idem_yade, os; print(os.path.realpath(idem_yade.__file__))"],
                         cwd=tmp_path, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == str((ROOT / "idem_yade" / "__init__.py").resolve())  # this checkout (editable)
    res = subprocess.run(["idem-yade", "run", "plates", "--help"], cwd=tmp_path, capture_output=True, text=True)
    assert res.returncode == 0 and "grain_image" in res.stdout and "voxel_size" in res.stdout, res.stderr
    again = subprocess.run(["bash", str(ROOT / "tools" / "setup.sh")], capture_output=True, text=True)
    assert "idem_yade installed (editable)" in again.stdout  # the second time: nothing to do
