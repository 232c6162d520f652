"""Progress bars: drawn on a terminal with rate and ETA, silent with --quiet, never in --json."""

import json
import os
import pty
import subprocess

import pytest

from .conftest import script


def _run_on_tty(args, env, cwd, stdout_tty=True):
    """Run a console script with stderr (and optionally stdout) on a pseudo-terminal."""
    master, slave = pty.openpty()
    p = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=slave if stdout_tty else subprocess.PIPE,
                         stderr=slave, env=dict(env, COLUMNS="120", TERM="xterm"), cwd=cwd)
    os.close(slave)
    chunks = []
    while True:
        try:
            data = os.read(master, 65536)
        except OSError:  # the child closed the terminal
            break
        if not data:
            break
        chunks.append(data)
    out = p.stdout.read().decode() if not stdout_tty else ""
    p.wait(timeout=120)
    os.close(master)
    return p.returncode, b"".join(chunks).decode(errors="replace"), out


@pytest.mark.parametrize("cmd", [
    ["optimize", "--model", "cpm", "--trials", "20"],
    ["meltcast", "pack", "--mono", "1", "--n-particles", "300", "--max-steps", "3000", "--threads", "1"],
])
def test_bars_on_a_terminal_and_silence_with_quiet(in_tmp, cli_env, cmd):
    rc, tty, _ = _run_on_tty([script(cmd[0]), *cmd[1:]], cli_env, in_tmp)
    assert rc == 0, tty
    assert "/s" in tty and "eta" in tty  # rate and time remaining
    rc, tty, _ = _run_on_tty([script(cmd[0]), *cmd[1:], "--quiet"], cli_env, in_tmp)
    assert rc == 0 and "eta" not in tty


def test_json_output_stays_clean_on_a_terminal(in_tmp, cli_env):
    rc, tty, out = _run_on_tty([script("optimize"), "--model", "cpm", "--trials", "10", "--json"], cli_env, in_tmp,
                               stdout_tty=False)
    assert rc == 0
    assert json.loads(out)["n_trials"] == 11
    assert "eta" not in tty
