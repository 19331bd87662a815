"""The console script itself: help, version, no traceback on misuse."""
import subprocess
import sys

from pipeline import __version__


def _run(*args):
    return subprocess.run([sys.executable, "-m", "pipeline.cli", *args], capture_output=True, text=True, timeout=120)


def test_version_and_help():
    r = _run("--version")
    assert r.returncode == 0 and __version__ in r.stdout
    r = _run("--help")
    assert r.returncode == 0 and "usage: orthopose" in r.stdout


def test_unknown_subcommand_is_a_usage_error():
    r = _run("no-such-command")
    assert r.returncode == 2 and "invalid choice" in r.stderr and "Traceback" not in r.stderr
