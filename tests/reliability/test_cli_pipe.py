"""Issue 15, logs and outputs: `fusionkit ... | head` in a real shell pipeline, for every command whose output
can be long. Python block-buffers a pipe, so the write that meets the closed pipe can be the flush at exit,
after the command returned; test_cli_exit.py's simulated pipe cannot see that case."""

import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow

GRAPH = """\
name: pipe
nodes:
  sim: {plugin: sim_vehicle, params: {preset: test1, duration: 4 s, seed: 1}}
  ekf: {plugin: ekf, inputs: {gyro: sim.gyro, accel: sim.accel}}
"""

CLOSED = "fusionkit: output pipe closed by the reader; output truncated"


def user_env() -> dict[str, str]:
    # as a user's shell has it: no PYTHONUNBUFFERED (with it, every print is written at once and the
    # flush at exit never fails)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}
    env["MPLBACKEND"] = "Agg"
    return env


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    d = tmp_path_factory.mktemp("pipe")
    (d / "g.yaml").write_text(GRAPH)
    out = d / "g.mcap"
    subprocess.run(
        [sys.executable, "-m", "fusionkit", "run", str(d / "g.yaml"), "-o", str(out), "-q"],
        check=True,
        env=user_env(),
        timeout=300,
    )
    return out


COMMANDS = {
    "plugins": lambda log: ["plugins"],
    "plugins NAME": lambda log: ["plugins", "ekf"],
    "configs": lambda log: ["configs"],
    "schema": lambda log: ["schema"],
    "log info": lambda log: ["log", "info", str(log)],
    "eval": lambda log: ["eval", str(log), "--no-plots", "--out", str(log.parent / "eval")],
}


def check_stderr(err: str, code: int) -> None:
    assert "Traceback" not in err and "Exception ignored" not in err, err
    if code == 1:
        assert err.strip().splitlines() == [CLOSED], err


@pytest.mark.parametrize("name", COMMANDS)
def test_a_real_pipe_into_head(name, log, tmp_path):
    args = " ".join(COMMANDS[name](log))
    status = tmp_path / "status"
    # fusionkit's own exit status, in plain POSIX sh (no pipefail): the pipeline's is head's
    script = f'{{ "{sys.executable}" -m fusionkit {args}; echo $? > "{status}"; }} | head -n 3'
    p = subprocess.run(["sh", "-c", script], capture_output=True, text=True, env=user_env(), timeout=300)
    assert p.returncode == 0, p.stderr
    assert len(p.stdout.splitlines()) == 3, p.stdout
    code = int(status.read_text())
    # 0 when the whole output fit into the pipe before head closed it, 1 (docs/reliability.md) when not
    assert code in (0, 1), (code, p.stderr)
    check_stderr(p.stderr, code)


@pytest.mark.parametrize("name", COMMANDS)
def test_a_pipe_closed_before_the_first_write(name, log):
    # the deterministic case: the reader is gone before fusionkit writes a byte
    r, w = os.pipe()
    os.close(r)
    try:
        p = subprocess.run(
            [sys.executable, "-m", "fusionkit", *COMMANDS[name](log)],
            stdout=w,
            stderr=subprocess.PIPE,
            text=True,
            env=user_env(),
            timeout=300,
        )
    finally:
        os.close(w)
    assert p.returncode == 1, p.stderr
    check_stderr(p.stderr, 1)


def test_a_closed_stdout_is_not_an_error():
    # started with no stdout at all (`>&-`): Python's sys.stdout is None and print() writes nothing
    p = subprocess.run(
        ["sh", "-c", f'"{sys.executable}" -m fusionkit configs >&-'],
        capture_output=True,
        text=True,
        env=user_env(),
        timeout=300,
    )
    assert p.returncode == 0 and p.stderr == "", p.stderr
