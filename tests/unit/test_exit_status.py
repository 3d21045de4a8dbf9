"""Distinct, documented exit statuses: each outcome its own, `rtctl --help` lists them."""

from __future__ import annotations

import subprocess
import sys

from rtctl.errors import ExitStatus

from ..conftest import ROOT


def run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=ROOT, timeout=120)


def test_help_lists_every_status_once():
    r = subprocess.run([sys.executable, "-m", "rtctl", "--help"], capture_output=True,
                       text=True, cwd=ROOT, timeout=60)
    assert r.returncode == ExitStatus.OK
    table = r.stdout.split("exit status:\n")[1].splitlines()
    assert [int(line.split()[0]) for line in table] == [int(s) for s in ExitStatus]


def test_a_usage_error_is_argparse_s_2():
    r = subprocess.run([sys.executable, "-m", "rtctl", "gains", "verify"], capture_output=True,
                       text=True, cwd=ROOT, timeout=60)
    assert r.returncode == ExitStatus.USAGE == 2
    assert "the following arguments are required: K.json" in r.stderr


def test_a_bug_keeps_its_traceback_and_exits_70_not_1():
    """1 means "the answer is no": an uncaught exception must not look like a failed check."""
    r = run("import sys\nfrom rtctl.apps import cli, handlers\n"
            "def boom(args):\n    raise RuntimeError('boom')\n"
            "handlers.cmd_record_info = boom\n"
            "sys.exit(cli.main(['record', 'info', 'x.mcap']))\n")
    assert r.returncode == ExitStatus.BUG == 70, r.stderr
    assert "Traceback" in r.stderr and "RuntimeError: boom" in r.stderr
    assert "this is a bug in rtctl (exit status 70)" in r.stderr


def test_no_daemon_is_4_and_a_missing_extra_6(tmp_path):
    r = subprocess.run([sys.executable, "-m", "rtctl", "status", "--socket",
                        str(tmp_path / "none.sock")], capture_output=True, text=True,
                       cwd=ROOT, timeout=60)
    assert r.returncode == ExitStatus.NO_DAEMON, r.stderr
    assert "no rtctl daemon at" in r.stderr
    r = run("import sys; sys.modules['cvxpy'] = None\nfrom rtctl.apps import cli\n"
            f"sys.exit(cli.main(['gains', 'synth', '-o', {str(tmp_path / 'K.json')!r}]))\n")
    assert r.returncode == ExitStatus.UNAVAILABLE, r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "K.json").exists()
