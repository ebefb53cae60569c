"""The `dig` command line: doctor works, errors are one line with a non-zero exit."""
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def run(*args):
    return subprocess.run([sys.executable, "-m", "fitting.cli", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)


def test_doctor_reports_a_working_render():
    r = run("doctor")
    assert r.returncode == 0, r.stderr
    assert "llvm_ad_rgb" in r.stdout or "cuda_ad_rgb" in r.stdout
    assert "13718 vertices" in r.stdout
    assert "(ok)" in r.stdout


def test_unknown_command_fails():
    r = run("no-such-command")
    assert r.returncode != 0
