"""Start one command as N processes of one distributed run on this machine, each told its place.

    python -m gralb_jax.launch -n 2 -- python -m gralb_jax.train --env hc_disabled --algo grbal --distributed

Each process gets GRALB_JAX_COORDINATOR (127.0.0.1 and a free port), GRALB_JAX_NUM_PROCESSES and
GRALB_JAX_PROCESS_ID, which `--distributed` reads; on the CPU it gets `--cpu-devices` XLA devices, on a GPU node
`--gpus` GPUs of its own (CUDA_VISIBLE_DEVICES). Every output line is prefixed with its process's id. Where a
process fails, the others end within GRALB_JAX_PEER_TIMEOUT seconds (their watchdog) or are stopped after it;
the exit status is the first failure's. On SLURM use `srun` instead: `--distributed` reads SLURM's variables.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time

from gralb_jax import distributed, runtime
from gralb_jax.errors import GralbError


def free_port() -> int:
    """A port of this machine that is free, and whose next port (the rendezvous's) is free too."""
    for _ in range(100):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        try:
            with socket.socket() as s:
                s.bind(("127.0.0.1", port + 1))
            return port
        except OSError:
            continue
    raise GralbError("no two free neighbouring ports on this machine")


def process_env(i: int, n: int, port: int, cpu_devices: int | None = None, gpus: int | None = None,
                base: dict | None = None) -> dict:
    """The environment of process i of n (coordinator on this machine's port)."""
    env = dict(os.environ if base is None else base)
    env.update({distributed.ENV_COORDINATOR: f"127.0.0.1:{port}", distributed.ENV_NUM_PROCESSES: str(n),
                distributed.ENV_PROCESS_ID: str(i), "PYTHONUNBUFFERED": "1"})
    if cpu_devices is not None:
        env["GRALB_JAX_CPU_DEVICES"] = str(cpu_devices)
    if gpus is not None:
        env["CUDA_VISIBLE_DEVICES"] = ",".join(str(g) for g in range(i * gpus, (i + 1) * gpus))
    return env


def start(command: list[str], n: int, port: int | None = None, cpu_devices: int | None = None,
          gpus: int | None = None, env: dict | None = None, cwd: str | None = None) -> list[subprocess.Popen]:
    """Start `command` as processes 0..n-1 of one run; stdout and stderr of each merged into its pipe."""
    port = port or free_port()
    return [subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=cwd,
                             env=process_env(i, n, port, cpu_devices, gpus, env)) for i in range(n)]


def wait(procs: list[subprocess.Popen], grace_s: float, echo=None) -> tuple[list[int], list[str]]:
    """Wait for every process; once one has failed, stop those still running after grace_s. Returns (exit
    statuses, outputs); echo(i, line) sees each line as it comes."""
    outputs = [[] for _ in procs]

    def read(i, p):
        for line in p.stdout:
            outputs[i].append(line)
            if echo:
                echo(i, line)

    readers = [threading.Thread(target=read, args=(i, p), daemon=True) for i, p in enumerate(procs)]
    for t in readers:
        t.start()
    failed_at = None
    while any(p.poll() is None for p in procs):
        if failed_at is None and any(p.poll() not in (None, 0) for p in procs):
            failed_at = time.monotonic()
        if failed_at is not None and time.monotonic() - failed_at > grace_s:
            for p in procs:
                if p.poll() is None:
                    p.kill()
        time.sleep(0.2)
    for t in readers:
        t.join(timeout=10)
    return [p.returncode for p in procs], ["".join(o) for o in outputs]


def main(argv=None) -> None:
    p = runtime.ArgumentParser(prog="python -m gralb_jax.launch", description=runtime.summary(__doc__))
    p.add_argument("-n", "--processes", type=int, required=True, help="how many processes")
    p.add_argument("--port", type=int, default=None, help="the coordinator's port (default: a free one)")
    p.add_argument("--cpu-devices", type=int, default=None, help="XLA CPU devices per process (default 1)")
    p.add_argument("--gpus", type=int, default=None, help="GPUs per process (CUDA_VISIBLE_DEVICES), on a GPU node")
    p.add_argument("command", nargs="+", help="the command every process runs (after --)")
    args = p.parse_args(argv)
    if args.processes < 1:
        raise GralbError(f"--processes must be >= 1, got {args.processes}")
    for name in ("cpu_devices", "gpus"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            raise GralbError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    procs = start(args.command, args.processes, args.port, args.cpu_devices, args.gpus)

    def forward(signum, _frame):
        for proc in procs:
            if proc.poll() is None:
                proc.send_signal(signum)

    signal.signal(signal.SIGINT, forward)
    signal.signal(signal.SIGTERM, forward)
    codes, _ = wait(procs, distributed.peer_timeout_s() + 30,
                    echo=lambda i, line: (sys.stdout.write(f"[{i}] {line}"), sys.stdout.flush()))
    for line in summary(codes):
        print(line, file=sys.stderr)
    bad = [c for c in codes if c]
    sys.exit(bad[0] if bad else 0)


def summary(codes: list[int]) -> list[str]:
    """A line for each process that a signal ended (its own error line, if any, is in its output): killed, or
    aborted by jax's distributed runtime, which ends every process at once where the coordinator, process 0, is
    gone."""
    n = len(codes)
    lines = []
    for i, c in enumerate(codes):
        if c is not None and c < 0:
            why = (f"aborted by jax's distributed runtime ({signal.Signals(-c).name})" if -c == signal.SIGABRT
                   else f"ended by {signal.Signals(-c).name}")
            lines.append(f"error: process {i} of {n} was {why}; {distributed.RESUME_ADVICE}")
    return lines


if __name__ == "__main__":
    runtime.run_cli(main)
