"""One run over several processes (GPUs of a node, or hosts) through `jax.distributed`.

`join` connects this process to the run (the coordinator's address, the process count and this process's id
from its arguments, else from GRALB_JAX_COORDINATOR / GRALB_JAX_NUM_PROCESSES / GRALB_JAX_PROCESS_ID as
`python -m gralb_jax.launch` sets them, else from SLURM or the cloud, as `jax.distributed.initialize` reads
them). `jax.devices()` then spans every process's devices; on the CPU the collectives run over gloo.

The rules the driver keeps: process 0 alone writes files other than checkpoints (metrics, TensorBoard,
READMEs, the console); every process takes part in each checkpoint (orbax's multi-process save and restore);
`agree` checks that every process runs the same config before anything compiles. A watchdog thread on every
process beats through the coordinator's key-value store: a peer that reports an error, stops beating for
`peer_timeout_s` (killed, hung, its host lost) or a coordinator that cannot be reached ends this process with one
`error:` line naming the process, within that time.
"""

from __future__ import annotations

import os
import sys
import threading
import time

import numpy as np

from gralb_jax.errors import GralbError

ENV_COORDINATOR, ENV_NUM_PROCESSES, ENV_PROCESS_ID = "GRALB_JAX_COORDINATOR", "GRALB_JAX_NUM_PROCESSES", "GRALB_JAX_PROCESS_ID"
ENV_PEER_TIMEOUT = "GRALB_JAX_PEER_TIMEOUT"
DEFAULT_PEER_TIMEOUT_S = 30.0
RESUME_ADVICE = "the checkpoints are whole: start every process again with --resume"
_PREFIX = "gralb_jax"
# This process's stderr as it was when it joined: a checkpoint's save holds file descriptor 2 in a temporary file
# (`runtime.stderr_held`), and an error line written while it does must still be seen.
_STDERR: list[int] = []


def _write_error(line: str) -> None:
    sys.stdout.flush()
    sys.stderr.flush()
    os.write(_STDERR[0] if _STDERR else 2, (line + "\n").encode())


def _client():
    """jax.distributed's client of this process (None before `join`); jax keeps it in its global state."""
    if "jax" not in sys.modules:  # a process that never imported jax (the launcher) has not joined
        return None
    from jax._src import distributed as jd  # noqa: PLC0415 - the client has no public accessor in jax 0.10/0.11

    return jd.global_state.client


def joined() -> bool:
    """Whether this process is part of a run over several processes (without starting a backend)."""
    return _client() is not None


def process_index() -> int:
    import jax  # noqa: PLC0415

    return jax.process_index() if joined() else 0


def process_count() -> int:
    import jax  # noqa: PLC0415

    return jax.process_count() if joined() else 1


def is_primary() -> bool:
    """Whether this process writes the run's files (process 0; a single process always)."""
    return process_index() == 0


def env_int(*names: str) -> int | None:
    """The first of the environment variables `names` that is set, as an integer (None where none is)."""
    for name in names:
        value = os.environ.get(name, "")
        if value != "":
            try:
                return int(value)
            except ValueError:
                raise GralbError(f"{name}={value!r} is not an integer") from None
    return None


def _process_of(key: str) -> int:
    """The process id that ends a key-value store key (".../<id>")."""
    return int(key.rsplit("/", 1)[1])


def peer_timeout_s() -> float:
    value = os.environ.get(ENV_PEER_TIMEOUT)
    try:
        t = DEFAULT_PEER_TIMEOUT_S if value in (None, "") else float(value)
    except ValueError:
        raise GralbError(f"{ENV_PEER_TIMEOUT}={value!r} is not a number of seconds") from None
    if not t > 0:
        raise GralbError(f"{ENV_PEER_TIMEOUT} must be > 0 seconds, got {value}")
    return t


def join(coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None,
         timeout_s: float = 120.0) -> tuple[int, int]:
    """Connect this process to the run and start its watchdog; returns (process id, process count). Call it
    before anything starts a JAX backend. Every process must join within timeout_s of the first."""
    import jax  # noqa: PLC0415
    from jax._src import xla_bridge  # noqa: PLC0415

    coordinator = coordinator or os.environ.get(ENV_COORDINATOR) or None
    num_processes = num_processes if num_processes is not None else env_int(ENV_NUM_PROCESSES)
    process_id = process_id if process_id is not None else env_int(ENV_PROCESS_ID)
    if num_processes is not None and num_processes < 1:
        raise GralbError(f"the process count must be >= 1, got {num_processes}")
    if process_id is not None and num_processes is not None and not 0 <= process_id < num_processes:
        raise GralbError(f"the process id must be in [0, {num_processes}), got {process_id}")
    if coordinator is not None and (":" not in coordinator or not coordinator.rsplit(":", 1)[1].isdigit()):
        raise GralbError(f"the coordinator address must be HOST:PORT, got {coordinator!r}")
    if joined():
        raise GralbError("this process has already joined a distributed run")
    if xla_bridge.backends_are_initialized():
        raise GralbError("join the distributed run before any JAX computation (a backend has already started)")
    peer = peer_timeout_s()
    # CPU devices' collectives between processes (GPUs use NCCL whatever this says); gloo is jax 0.10's and
    # 0.11's default, named here so that a changed default does not leave CPU runs without collectives.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    if None in (coordinator, num_processes, process_id):
        coordinator, num_processes, process_id = _detected(coordinator, num_processes, process_id, timeout_s)
    # jaxlib aborts the process (a page of C++ logs) where the coordinator cannot be reached or a peer does not
    # register in time: a rendezvous of our own first turns both into one line.
    rendezvous(coordinator, num_processes, process_id, timeout_s)
    where = f"process {process_id} of {num_processes}"
    try:
        # jax's own heartbeat ends a process abruptly (a C++ abort); ours (`peer_timeout_s`) comes first.
        jax.distributed.initialize(coordinator, num_processes, process_id, initialization_timeout=int(timeout_s),
                                   heartbeat_timeout_seconds=int(3 * peer + 30))
    except (ValueError, TypeError) as e:
        raise GralbError(f"cannot join the distributed run ({where}): {str(e).splitlines()[0]}; give the coordinator "
                         f"HOST:PORT, the process count and this process's id (or run under SLURM)") from None
    except Exception as e:  # noqa: BLE001 - jaxlib's runtime error for an unreachable coordinator or a missing peer
        first = (str(e).splitlines() or [type(e).__name__])[0][:200]
        raise GralbError(f"{where} could not join the run at coordinator {coordinator or '(from the environment)'} within "
                         f"{timeout_s:.0f} s ({first}): start every process with the same coordinator address and "
                         f"process count, within {timeout_s:.0f} s of each other") from None
    if not _STDERR:
        _STDERR.append(os.dup(2))
    _Watchdog.start(peer)
    return jax.process_index(), jax.process_count()


def _detected(coordinator, num_processes, process_id, timeout_s):
    """The unset ones of (coordinator, count, id) from the cluster's environment (SLURM, the cloud), as
    jax.distributed.initialize finds them."""
    from jax._src import clusters  # noqa: PLC0415 - the detection jax.distributed.initialize runs

    try:
        coordinator, num_processes, process_id, _ = clusters.ClusterEnv.auto_detect_unset_distributed_params(
            coordinator, num_processes, process_id, None, None, int(timeout_s))
    except Exception as e:  # noqa: BLE001
        raise GralbError(f"cannot find this run's processes in the environment ({(str(e).splitlines() or [''])[0]})") from None
    missing = [what for what, v in (("the coordinator's HOST:PORT", coordinator), ("the process count", num_processes),
                                    ("this process's id", process_id)) if v is None]
    if missing:
        raise GralbError(f"--distributed needs {', '.join(missing)}: give --coordinator, --num-processes and "
                         f"--process-id (or {ENV_COORDINATOR}, {ENV_NUM_PROCESSES}, {ENV_PROCESS_ID}), start the "
                         f"processes with python -m gralb_jax.launch, or run under SLURM")
    return coordinator, num_processes, process_id


def rendezvous(coordinator: str, num_processes: int, process_id: int, timeout_s: float) -> None:
    """Wait until every process of the run is alive, over TCP on the coordinator's port + 1: process 0 listens
    and answers once all have said hello; the others connect. One GralbError line, on every process that is
    still there, where the coordinator cannot be reached or a process has not come within timeout_s."""
    import socket  # noqa: PLC0415

    host, port = coordinator.rsplit(":", 1)
    host, port = host.strip("[]"), int(port) + 1
    deadline = time.monotonic() + timeout_s
    if num_processes == 1:
        return
    if process_id == 0:
        with socket.create_server(("", port), reuse_port=False) as server:
            server.settimeout(0.5)
            peers: dict[int, socket.socket] = {}
            try:
                while len(peers) < num_processes - 1:
                    if time.monotonic() > deadline:
                        late = sorted(set(range(1, num_processes)) - set(peers))
                        raise GralbError(f"process 0 of {num_processes}: process(es) {late} did not join within "
                                         f"{timeout_s:.0f} s (start every process with the same coordinator "
                                         f"{coordinator} and process count, or raise --join-timeout)")
                    try:
                        conn, _ = server.accept()
                    except TimeoutError:
                        continue
                    conn.settimeout(max(deadline - time.monotonic(), 1.0))
                    try:
                        hello = conn.recv(64).decode().split()
                    except OSError:
                        conn.close()
                        continue
                    if len(hello) == 3 and hello[0] == "gralb_jax" and hello[2] == str(num_processes):
                        peers[int(hello[1])] = conn
                    else:
                        conn.sendall(b"mismatch\n")
                        conn.close()
                for conn in peers.values():
                    conn.sendall(b"go\n")
            finally:
                for conn in peers.values():
                    conn.close()
        return
    reply = ""
    while time.monotonic() < deadline:
        try:
            with socket.create_connection((host, port), timeout=max(deadline - time.monotonic(), 0.5)) as conn:
                conn.sendall(f"gralb_jax {process_id} {num_processes}\n".encode())
                conn.settimeout(max(deadline - time.monotonic(), 0.5))
                reply = conn.recv(64).decode().strip()
            break
        except OSError:
            time.sleep(0.5)
    if reply == "go":
        return
    if reply == "mismatch":
        raise GralbError(f"process {process_id} of {num_processes}: the coordinator {coordinator} runs with another "
                         f"process count: start every process with the same --num-processes")
    raise GralbError(f"process {process_id} of {num_processes} could not reach the coordinator {host}:{port} (its "
                     f"port + 1) within {timeout_s:.0f} s, or not every process joined: check the address, start "
                     f"process 0 and every other process within {timeout_s:.0f} s of each other")


_SEQ: dict[str, int] = {}


def barrier(name: str, timeout_s: float | None = None) -> None:
    """Wait until every process reaches this point (nothing in a single process). Every process must call the
    same barriers in the same order."""
    client = _client()
    if client is None:
        return
    n = _SEQ[name] = _SEQ.get(name, -1) + 1
    client.wait_at_barrier(f"{_PREFIX}:{name}:{n}", int(1000 * (timeout_s or 3 * peer_timeout_s() + 600)))


def agree(name: str, text: str) -> None:
    """Raise the same one-line GralbError on every process where the processes' `text` differ (their config);
    nothing in a single process."""
    client = _client()
    if client is None:
        return
    import jax  # noqa: PLC0415

    client.key_value_set(f"{_PREFIX}/agree/{name}/{jax.process_index()}", text, allow_overwrite=True)
    barrier(f"agree-{name}")
    got = dict(client.key_value_dir_get(f"{_PREFIX}/agree/{name}/"))
    texts = {_process_of(k): v for k, v in got.items()}
    differ = sorted(p for p, v in texts.items() if v != texts.get(0))
    if differ:
        raise GralbError(f"process {differ[0]}'s {name} differs from process 0's: every process must run the same "
                         f"command (the same config and overrides)")


def primary_decides(name: str, value: bool) -> bool:
    """Process 0's `value`, on every process (a decision all must take alike); this process's own alone."""
    client = _client()
    if client is None:
        return value
    import jax  # noqa: PLC0415

    n = _SEQ[name] = _SEQ.get(name, -1) + 1
    key = f"{_PREFIX}/decide/{name}/{n}"
    if jax.process_index() == 0:
        client.key_value_set(key, "1" if value else "0")
        return value
    return client.blocking_key_value_get(key, int(1000 * (3 * peer_timeout_s() + 600))) == "1"


def host(tree):
    """Every leaf of a pytree of arrays as a numpy array on this host, whether or not it spans other processes'
    devices (a sharded one is gathered)."""
    import jax  # noqa: PLC0415

    def one(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable and not x.is_fully_replicated:
            from jax.experimental import multihost_utils  # noqa: PLC0415

            return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        return np.asarray(x)

    return jax.tree.map(one, tree)


def report_failure(message: str) -> None:
    """Tell the other processes why this one stops (their watchdogs end them with it); nothing alone."""
    client = _client()
    if client is None:
        return
    import jax  # noqa: PLC0415

    _Watchdog.stop()
    try:
        client.key_value_set(f"{_PREFIX}/failed/{jax.process_index()}", message[:500], allow_overwrite=True)
    except Exception:  # noqa: BLE001 - the coordinator may be the one that is gone
        pass


def finish() -> None:
    """This process has ended its work: its peers stop expecting its beat (call it before the exit's shutdown)."""
    client = _client()
    if client is None:
        return
    import jax  # noqa: PLC0415

    _Watchdog.stop()
    try:
        client.key_value_set(f"{_PREFIX}/done/{jax.process_index()}", "1", allow_overwrite=True)
    except Exception:  # noqa: BLE001
        pass


# Held by the first thread that ends the process (the main thread's error or the watchdog's), so that the
# process prints one error line: the other thread leaves the ending to it.
_ENDING = threading.Lock()


def end(message: str, code: int) -> None:
    """Leave a run that failed here: the error line (naming this process), the peers told, and the process ended
    now (jax's exit-time shutdown would otherwise wait for the peers, then abort with a page of logs)."""
    if not _ENDING.acquire(blocking=False):
        threading.Event().wait()  # the watchdog is ending the process for a peer's sake
    _write_error(f"error: process {process_index()} of {process_count()}: {message}")
    report_failure(message)
    _await_peers()
    os._exit(code)


def _await_peers(gone: frozenset = frozenset()) -> None:
    """On process 0, before it ends: wait until every peer not in `gone` has said it ends too (a failed or done
    key), at most the peer timeout. Process 0 hosts jax's coordination service, and its end makes jaxlib abort
    every peer at once, before a peer could print its own line."""
    client = _client()
    if client is None:
        return
    import jax  # noqa: PLC0415

    if jax.process_index() != 0:
        return
    waiting = set(range(1, jax.process_count())) - set(gone)
    deadline = time.monotonic() + peer_timeout_s()
    while waiting and time.monotonic() < deadline:
        try:
            for kind in ("failed", "done"):
                waiting -= {_process_of(k) for k, _ in client.key_value_dir_get(f"{_PREFIX}/{kind}/")}
        except Exception:  # noqa: BLE001
            return
        time.sleep(0.1)


def wait_for_peers() -> None:
    """After a collective failed here: give the watchdog time to find which peer stopped (it then ends this
    process with that peer's name); returns where none did within the peer timeout."""
    if _client() is None or _Watchdog.instance is None:
        return
    time.sleep(peer_timeout_s() + 5)


class _Watchdog:
    """A daemon thread that beats every `period` seconds through the coordinator's key-value store and ends
    this process (one `error:` line, exit status 3) where a peer has failed, has stopped beating for
    `peer_timeout_s`, or the coordinator has been unreachable that long."""

    instance: _Watchdog | None = None

    def __init__(self, peer_timeout: float, period: float = 1.0):
        import jax  # noqa: PLC0415

        self.me, self.n = jax.process_index(), jax.process_count()
        self.peer_timeout, self.period = peer_timeout, period
        self.stopped = threading.Event()
        self.thread = threading.Thread(target=self._run, name="gralb_jax-watchdog", daemon=True)

    @classmethod
    def start(cls, peer_timeout: float) -> None:
        cls.instance = cls(peer_timeout)
        cls.instance.thread.start()

    @classmethod
    def stop(cls) -> None:
        if cls.instance is not None:
            cls.instance.stopped.set()

    def _run(self) -> None:
        client = _client()
        beats: dict[int, tuple[str, float]] = {}
        reached = time.monotonic()
        count = 0
        while not self.stopped.wait(self.period):
            now = time.monotonic()
            try:
                count += 1
                client.key_value_set(f"{_PREFIX}/beat/{self.me}", str(count), allow_overwrite=True)
                failed = dict(client.key_value_dir_get(f"{_PREFIX}/failed/"))
                done = {_process_of(k) for k, _ in client.key_value_dir_get(f"{_PREFIX}/done/")}
                seen = dict(client.key_value_dir_get(f"{_PREFIX}/beat/"))
                reached = now
            except Exception:  # noqa: BLE001 - the coordinator (process 0) is gone or unreachable
                if self.me != 0 and now - reached > self.peer_timeout and not self.stopped.is_set():
                    self._end(f"process 0 of {self.n}, the coordinator, has been unreachable for "
                              f"{now - reached:.0f} s (it stopped, or its host was lost)")
                continue
            if self.stopped.is_set():
                return
            for key, message in sorted(failed.items()):
                peer = _process_of(key)
                if peer != self.me:
                    self._end(f"process {peer} of {self.n} stopped: {message}")
                    return
            for peer in range(self.n):
                if peer == self.me or peer in done:
                    continue
                value = seen.get(f"{_PREFIX}/beat/{peer}")
                last = beats.get(peer)
                if last is None or last[0] != value:
                    beats[peer] = (value, now)
                elif now - last[1] > self.peer_timeout:
                    self._end(f"process {peer} of {self.n} stopped responding {now - last[1]:.0f} s ago "
                              f"(killed, hung, or its host lost)", silent=peer)
                    return

    def _end(self, what: str, silent: int | None = None) -> None:
        """End this process for a peer's sake: its line, then its done key (process 0 waits for the other
        peers', all but the `silent` one that stopped beating)."""
        if self.stopped.is_set() or not _ENDING.acquire(blocking=False):
            return  # stopped, or the main thread is ending the process with its own error
        self.stopped.set()
        _write_error(f"error: {what}; process {self.me} stops too; {RESUME_ADVICE}")
        try:
            _client().key_value_set(f"{_PREFIX}/done/{self.me}", "1", allow_overwrite=True)
        except Exception:  # noqa: BLE001 - the coordinator may be the one that is gone
            pass
        _await_peers(frozenset() if silent is None else frozenset({silent}))
        os._exit(3)


__all__ = ["agree", "barrier", "end", "env_int", "finish", "host", "is_primary", "join", "joined", "peer_timeout_s",
           "primary_decides", "process_count", "process_index", "report_failure", "wait_for_peers"]
