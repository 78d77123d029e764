"""A control law from its own package (examples/custom_law): installed into a fresh virtual environment it
is listed by `grind laws`, validated with the config, and runs offline (grind sim, grind sweep) and live
(grind up); without the package the same config is refused naming the key.

The fresh venv has no pip and no packages of its own: a .pth line adds the project venv's site-packages
(the project, its dependencies, setuptools for the editable build), and the project venv's pip installs
the example into it (`pip --python`), offline: --no-deps --no-build-isolation."""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
import sysconfig

import pytest
from conftest import CONFIGS, ROOT, free_port
from test_live import LOCKSTEP, SHORT

LUMP = str(CONFIGS / "paper_case3_lump_1mm.yaml")
ENV = dict(os.environ, RERUN_ANALYTICS="0", PIP_NO_INDEX="1", PIP_DISABLE_PIP_VERSION_CHECK="1")


@pytest.fixture(scope="module")
def venv_python(tmp_path_factory):
    root = tmp_path_factory.mktemp("custom_law")
    venv = root / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    site_dir = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                              check=True, capture_output=True, text=True).stdout.strip()
    project_site = sysconfig.get_paths()["purelib"]
    (venv / site_dir / "grind_project.pth").write_text(f"import site; site.addsitedir({project_site!r})\n")
    src = root / "custom_law"  # a copy: the editable build writes its metadata next to the sources
    shutil.copytree(ROOT / "examples" / "custom_law", src)
    r = subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "-q", "--no-deps",
                        "--no-build-isolation", "-e", str(src)], capture_output=True, text=True, timeout=300, env=ENV)
    assert r.returncode == 0, r.stdout + r.stderr
    return str(py)


def grind(python: str, *args: str, timeout: float = 180) -> subprocess.CompletedProcess:
    return subprocess.run([python, "-m", "grind.cli", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, env=ENV)


def test_grind_laws_lists_the_installed_law_with_its_keys(venv_python):
    r = grind(venv_python, "laws", "--json")
    assert r.returncode == 0, r.stderr
    laws = {law["name"]: law for law in json.loads(r.stdout)["laws"]}
    assert {"paper", "admittance", "force_limit", "soft_cap"} <= set(laws)
    keys = {k["key"]: k for k in laws["soft_cap"]["keys"]}
    assert set(keys) == {"control.soft_cap.onset_fraction", "control.soft_cap.gain_um_per_N",
                         "control.soft_cap.max_shift_mm", "control.soft_cap.tau_s"}
    assert keys["control.soft_cap.gain_um_per_N"]["default"] == 10.0
    assert keys["control.soft_cap.gain_um_per_N"]["range"] == ">= 0, <= 100"
    assert laws["soft_cap"]["origin"] == "soft_cap_law"
    text = grind(venv_python, "laws").stdout
    assert "soft_cap: position control" in text and "control.soft_cap.max_shift_mm = 2.0" in text


def test_the_config_reference_documents_its_keys_unless_asked_for_the_built_in_ones(venv_python):
    def reference(*args):
        r = subprocess.run([venv_python, "tools/config_reference.py", *args], cwd=ROOT, capture_output=True,
                           text=True, timeout=120, env=ENV)
        assert r.returncode == 0, r.stderr
        return r.stdout

    everything, builtin = reference(), reference("--builtin-only")
    assert "| `control.soft_cap.gain_um_per_N` | `10.0` | >= 0, <= 100 |" in everything
    assert "control.soft_cap" not in builtin and "| `control.force_limit." in builtin
    committed = (ROOT / "docs" / "configuration.md").read_text()
    assert "<!-- CONFIG-REFERENCE -->\n" + builtin.rstrip("\n") + "\n" in committed


def test_its_section_is_validated_like_a_built_in_one(venv_python):
    r = grind(venv_python, "sim", LUMP, "--set", "control.law=soft_cap", "--set", "control.soft_cap.gain_um_per_N=500")
    assert r.returncode == 2 and "control.soft_cap.gain_um_per_N" in r.stderr, r.stderr
    r = grind(venv_python, "sim", LUMP, "--set", "control.soft_cap.gain=1")
    assert r.returncode == 2 and "control.soft_cap.gain: unknown key" in r.stderr, r.stderr


def test_without_the_package_the_law_is_unknown():
    r = grind(sys.executable, "sim", LUMP, "--set", "control.law=soft_cap")
    assert r.returncode == 2 and "control.law: unknown control law 'soft_cap'" in r.stderr, r.stderr
    r = grind(sys.executable, "sim", LUMP, "--set", "control.soft_cap.gain_um_per_N=5")
    assert r.returncode == 2 and "control.soft_cap: unknown key" in r.stderr, r.stderr


def test_it_runs_offline_and_its_keys_act(venv_python, tmp_path):
    """grind sweep over the law's own gain: with 0 it is plain position control, which rides the 1 mm lump
    (the force far above F_nmax = 150 N); with the default 10 um/N the back-off holds the peak well down."""
    out = tmp_path / "sweep"
    r = grind(venv_python, "sweep", LUMP, "--set", "control.law=soft_cap", "--set", "workpiece.length_mm=16",
              "--vary", "control.soft_cap.gain_um_per_N=0,10", "--out", str(out), "--jobs", "2", "--quiet",
              timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    rows = {float(row["control.soft_cap.gain_um_per_N"]): row for row in csv.DictReader(open(out / "sweep.csv"))}
    assert rows[0.0]["status"] == rows[10.0]["status"] == "ok"
    fn_off, fn_on = float(rows[0.0]["fn_max_N"]), float(rows[10.0]["fn_max_N"])
    assert fn_off > 250.0 and fn_on < 0.7 * fn_off, (fn_off, fn_on)
    # grind sim with the law writes its name and its section into metrics.json
    r = grind(venv_python, "sim", LUMP, "--set", "control.law=soft_cap", "--set", "workpiece.length_mm=16",
              "--out", str(tmp_path / "sim"), "--no-plots", "--quiet")
    assert r.returncode == 0, r.stdout + r.stderr
    m = json.loads((tmp_path / "sim" / "metrics.json").read_text())
    assert m["config"]["control"]["law"] == "soft_cap"
    assert m["config"]["control"]["soft_cap"]["gain_um_per_N"] == 10.0
    assert m["fn_max_N"] == pytest.approx(fn_on, rel=1e-6)


def test_it_runs_live(venv_python, tmp_path):
    """grind up in lockstep (docs/lockstep.md): the controller daemon builds the package's law; the run
    finishes ok and the plant's physics is the offline simulation's of the same config."""
    out = tmp_path / "up"
    sets = [*SHORT, *LOCKSTEP, f"transport.zenoh.listen_endpoints=[tcp/127.0.0.1:{free_port()}]",
            "control.law=soft_cap"]
    args = ["up", str(CONFIGS / "case3_1khz_tuned.yaml"), "--out", str(out), "--rerun", "off"]
    for s in sets:
        args += ["--set", s]
    r = grind(venv_python, *args, timeout=240)
    assert r.returncode == 0, r.stdout + r.stderr
    m = json.loads((out / "metrics.json").read_text())
    pm = json.loads((out / "plant_metrics.json").read_text())
    assert m["status"] == "ok" and pm["status"] == "ok"
    assert m["config"]["control"]["law"] == "soft_cap"
    sim = grind(venv_python, "sim", str(CONFIGS / "case3_1khz_tuned.yaml"), *sum((["--set", s] for s in sets), []),
                "--out", str(tmp_path / "sim"), "--no-plots", "--quiet")
    assert sim.returncode == 0, sim.stdout + sim.stderr
    offline = json.loads((tmp_path / "sim" / "metrics.json").read_text())
    for key in ("fn_max_N", "fn_feature_median_N", "feature_removed_mm"):
        assert pm[key] == pytest.approx(offline[key], rel=1e-6), (key, pm[key], offline[key])
