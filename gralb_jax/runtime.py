"""Process set-up for entry points: XLA flags, compilation cache, matmul precision and logging, and the
XLA compile options of the training and evaluation programs. Nothing here runs on import."""

from __future__ import annotations

import argparse
import contextlib
import logging
import multiprocessing
import os
import sys
import time
import warnings
from importlib import metadata

from gralb_jax import distributed
from gralb_jax.errors import GralbError, WriteError

# XLA's command-buffer command types: kernels and library calls, plus loops and conditionals as CUDA graph
# conditional nodes (benchmarks.latency's `command_buffer_with_loops`). A per-executable option replaces
# the whole list; XLA_FLAGS' "+WHILE" form is not parsed there.
LOOP_COMMAND_BUFFER = "FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"


def _add_xla_flag(flag: str) -> None:
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + flag).strip()


def configure_xla() -> None:
    """Set the XLA flags gralb_jax relies on, unless XLA_FLAGS already names them. Takes effect only
    before JAX starts a backend (the first computation), so entry points call it first.

    - `--xla_cpu_use_fusion_emitters=false` with jaxlib 0.10: XLA's CPU fusion emitters make MJX
      kinematics of deep chains exponentially slow (the 7-DoF arm: 4 vs 8.5k vmapped steps/s on a
      2-core CPU; benchmarks/README.md). XLA aborts on flags it does not know, and its CPU backend is
      retiring the legacy emitters, so the flag is only set on the jaxlib line it was measured on.
    - PJRT_NPROC=1 (one XLA CPU intra-op thread) unless set: jaxlib's batched LAPACK kernels (MJX's
      Cholesky of the mass matrix, LU) split a large batch into tasks on that pool and block their pool
      thread until the tasks finish, so when every pool thread is so blocked the process hangs with all
      threads idle (hc_pier PPO at `small` hung in its first iteration, every time, with 2 threads on a
      2-core CPU). One thread runs the batch inline and cannot hang; on the 2-core CPU it cost nothing
      measurable (benchmarks/README.md). With GRALB_JAX_CPU_DEVICES the XLA default stays.
    - GRALB_JAX_CPU_DEVICES=N (or auto: one per core) splits the CPU into N host devices, so the
      data-parallel mesh (gralb_jax.sharding) spreads collection over the cores.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    try:
        jaxlib = metadata.version("jaxlib")
    except metadata.PackageNotFoundError:
        jaxlib = ""
    if "xla_cpu_use_fusion_emitters" not in flags and jaxlib.startswith("0.10."):
        _add_xla_flag("--xla_cpu_use_fusion_emitters=false")
    cpu_devices = os.environ.get("GRALB_JAX_CPU_DEVICES", "").strip()
    if cpu_devices and "xla_force_host_platform_device_count" not in flags:
        if cpu_devices == "auto":
            n = os.cpu_count() or 1
        elif cpu_devices.isdigit() and int(cpu_devices) >= 1:
            n = int(cpu_devices)
        else:
            raise GralbError(f"GRALB_JAX_CPU_DEVICES={cpu_devices!r}: give a device count >= 1 or 'auto'")
        _add_xla_flag(f"--xla_force_host_platform_device_count={n}")
    elif not cpu_devices:
        os.environ.setdefault("PJRT_NPROC", "1")


def setup(matmul_precision: str = "default") -> None:
    """Everything an entry point sets before its first computation: XLA flags, the persistent
    compilation cache (GRALB_JAX_CACHE, default ./.jax_cache; 0 turns it off), the float32 matmul
    precision, and quiet logging."""
    configure_xla()
    import jax

    cache = os.environ.get("GRALB_JAX_CACHE", os.path.join(os.getcwd(), ".jax_cache"))
    if cache and cache != "0":
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    if matmul_precision != "default":
        jax.config.update("jax_default_matmul_precision", matmul_precision)
    quiet()
    if os.environ.get("GRALB_JAX_COMPILE_LOG"):
        log_compiles(os.environ["GRALB_JAX_COMPILE_LOG"])


_COMPILE_LOGS: set[str] = set()


def log_compiles(path: str, label=lambda: os.environ.get("GRALB_JAX_COMPILE_LABEL", "")) -> None:
    """Append to the file `path` one JSON line per XLA compilation (`backend_compile_duration`) and per trace
    of a jitted function (`jaxpr_trace_duration`) over 0.05 s, with its seconds, and per persistent-cache
    lookup of a compiled program (`hit` or `miss`, with its key): {"event", "fun", "s" or "key", "label",
    "pid", "t"}. label() names the work in progress (default: $GRALB_JAX_COMPILE_LABEL, which the processes
    this one starts inherit). A key missed twice in one log is a program compiled twice. Entry points do this
    where GRALB_JAX_COMPILE_LOG is set; once per path and process."""
    import json  # noqa: PLC0415

    import jax  # noqa: PLC0415

    if path in _COMPILE_LOGS:
        return
    _COMPILE_LOGS.add(path)

    def write(row: dict) -> None:
        row.update(label=label(), pid=os.getpid(), t=round(time.time(), 1))
        with open(path, "a") as f:  # one short append per line: lines of several processes do not interleave
            f.write(json.dumps(row) + "\n")

    def on_duration(event, duration, **kwargs):
        if event.endswith(("backend_compile_duration", "jaxpr_trace_duration")) and duration > 0.05:
            write({"event": event.rsplit("/", 1)[1], "fun": str(kwargs.get("fun_name", "")), "s": round(duration, 3)})

    compiler = logging.getLogger("jax._src.compiler")  # where jax logs each lookup, at DEBUG

    class CacheLookups(logging.Handler):
        def emit(self, record):
            # the template, not the message: no DEBUG record of jax's compiler is formatted for nothing
            template = str(record.msg)
            if ("compilation cache hit" in template or "COMPILATION CACHE MISS" in template) and len(record.args) == 2:
                write({"event": "hit" if "hit" in template else "miss", "fun": str(record.args[0]),
                       "key": str(record.args[1])})
            if record.levelno >= logging.WARNING and compiler.parent is not None:
                compiler.parent.handle(record)  # what jax would have shown; its DEBUG lines stay off stderr

    jax.monitoring.register_event_duration_secs_listener(on_duration)
    compiler.addHandler(CacheLookups(logging.DEBUG))
    compiler.setLevel(logging.DEBUG)
    compiler.propagate = False


def gpu_autotune_level() -> int | None:
    """XLA's GPU autotune level for gralb_jax's programs: GRALB_JAX_GPU_AUTOTUNE (0-4), else None (XLA's own
    default, 4), also where that variable is `xla` or XLA_FLAGS names the flag. Off (0), a `paper` GrBAL
    iteration compiled in 42.3 s instead of 126.9 s on an H100, but a whole `paper` MB run with it off collected
    at 65.7 s an iteration on an H200 against 5-8 s autotuned (benchmarks/README.md), so it stays opt-in."""
    if "xla_gpu_autotune_level" in os.environ.get("XLA_FLAGS", ""):
        return None
    value = os.environ.get("GRALB_JAX_GPU_AUTOTUNE", "xla").strip()
    if value == "xla":
        return None
    if value not in ("0", "1", "2", "3", "4"):
        raise GralbError(f"GRALB_JAX_GPU_AUTOTUNE={value!r}: give an autotune level 0-4, or xla for XLA's default")
    return int(value)


def compiler_options(cuda_graph_loops: bool, backend: str | None = None) -> dict:
    """XLA compile options (jax.jit's compiler_options) of the training and evaluation programs on `backend`
    (default: jax's): `cuda_graph_loops` puts while loops and conditionals inside the CUDA graph, and on a
    GPU autotuning is at `gpu_autotune_level`. The CPU gets none of these."""
    if backend is None:
        import jax  # noqa: PLC0415 - the backend is known only once jax runs

        backend = jax.default_backend()
    if backend not in ("gpu", "cuda", "rocm"):
        return {}
    out = {"xla_gpu_enable_command_buffer": LOOP_COMMAND_BUFFER} if cuda_graph_loops else {}
    level = gpu_autotune_level()
    if level is not None:
        out["xla_gpu_autotune_level"] = level
    return out


def quiet() -> None:
    """Silence warnings a user can do nothing about: MuJoCo's on every brax asset compile, brax's
    maintenance notice, absl and MJX logging."""
    warnings.filterwarnings("ignore", message=".*settotalmass.*")
    warnings.filterwarnings("ignore", category=UserWarning, module="brax")
    logging.getLogger("absl").setLevel(logging.ERROR)
    for name in ("mujoco", "mujoco.mjx", "jax._src.xla_bridge"):
        logging.getLogger(name).setLevel(logging.ERROR)


def check_output_dir(path: str, what: str = "output folder") -> str:
    """`path` as a folder a command may write into, checked before any work: a folder, or a name that can
    become one (not a file, not under a file, its nearest existing parent writable); a one-line error
    otherwise."""
    if os.path.exists(path) and not os.path.isdir(path):
        raise GralbError(f"{what} {path!r} is a file, not a folder")
    _check_parent(path, what)
    return path


def check_output_file(path: str, what: str = "output file") -> str:
    """`path` as a file a command may write, checked before any work: not a folder, its folder existing and
    writable; a one-line error otherwise."""
    if os.path.isdir(path):
        raise GralbError(f"{what} {path!r} is a folder; name a file")
    parent = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(parent):
        raise GralbError(f"{what} {path!r}: its folder {parent!r} does not exist")
    if not os.access(parent, os.W_OK):
        raise GralbError(f"{what} {path!r}: its folder {parent!r} is not writable")
    return path


def _check_parent(path: str, what: str) -> None:
    head = os.path.abspath(path)
    while not os.path.exists(head):
        head = os.path.dirname(head)
    if not os.path.isdir(head):
        raise GralbError(f"{what} {path!r} lies under the file {head!r}")
    if not os.access(head, os.W_OK):
        raise GralbError(f"{what} {path!r}: {head!r} is not writable")


def write_text(path: str, text: str) -> None:
    """Write text to path atomically (a temporary file beside it, then a rename): an interrupted or failed write
    leaves the previous file whole; a failed one (a full disk) is a one-line error."""
    tmp = f"{path}.tmp{os.getpid()}"
    try:
        with open(tmp, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except OSError as e:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise WriteError(f"could not write {path}: {e.strerror or e}") from None


def write_json(path: str, obj, indent: int | None = 1) -> None:
    """Write obj as JSON to path atomically (`write_text`)."""
    import json  # noqa: PLC0415

    write_text(path, json.dumps(obj, indent=indent))


def code_version(path: str | None = None) -> dict:
    """{"commit": the git HEAD of the checkout holding `path` (default: this package), "dirty": whether its
    tracked files differ from HEAD}; both None outside a git checkout (an installed wheel)."""
    import subprocess  # noqa: PLC0415

    where = os.path.dirname(os.path.abspath(path or __file__))
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=where, capture_output=True, text=True, timeout=30)
        status = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=where,
                                capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    if commit.returncode or status.returncode:
        return {"commit": None, "dirty": None}
    return {"commit": commit.stdout.strip(), "dirty": bool(status.stdout.strip())}


def process_identity(pid: int | None = None) -> dict:
    """{"pid", "start", "boot"}: a process as a lock names it. start: its start time in clock ticks since boot
    (/proc/<pid>/stat), boot: this boot's id, so that a PID reused by another process, or after a reboot, is
    told apart from the one that took the lock (both None where /proc has no such process or none at all)."""
    pid = os.getpid() if pid is None else pid
    start = boot = None
    try:
        with open(f"/proc/{pid}/stat") as f:
            # the command name (field 2) may hold spaces and parentheses: split after its last ')'
            start = int(f.read().rsplit(")", 1)[1].split()[19])
        with open("/proc/sys/kernel/random/boot_id") as f:
            boot = f.read().strip()
    except (OSError, ValueError, IndexError):
        pass
    return {"pid": pid, "start": start, "boot": boot}


def holder_alive(holder: dict) -> bool:
    """Whether the process a lock names (`process_identity` with the same host) still runs: its PID is alive and,
    where the lock recorded them, it started at the same time in the same boot."""
    pid = holder.get("pid")
    if not _alive(pid):
        return False
    if holder.get("start") is None:
        return True  # a lock written without the start time: the PID alone decides
    now = process_identity(pid)
    return now["start"] == holder.get("start") and now["boot"] == holder.get("boot")


class FolderLock:
    """One writer per folder: `with FolderLock(folder, "training"):` holds `folder/.lock` (the holder's PID, its
    start time, the boot, host and purpose) while it runs. A second writer meets a one-line error naming the
    holder. A lock is taken over, with a warning naming what was found, where its holder no longer runs (the same
    host, and no process with that PID and start time: it died, or its PID now belongs to another process) and
    where it cannot be read (it is written whole and linked into place, so a readable one is never half-written).
    `cover(pids)` adds processes the holder started (a grid's workers): the lock is alive while any of them runs."""

    NAME = ".lock"

    def __init__(self, folder: str, purpose: str, name: str | None = None):
        self.path, self.purpose = os.path.join(folder, name or self.NAME), purpose
        self._me: dict = {}

    def held(self) -> bool:
        """Whether the lock exists and its holder lives (a lock that cannot be read counts as not held)."""
        if not os.path.exists(self.path):
            return False
        holder, why = self._holder()
        return holder is not None and not self._stale(holder, why)

    def __enter__(self):
        import json  # noqa: PLC0415
        import socket  # noqa: PLC0415

        os.makedirs(os.path.dirname(self.path), exist_ok=True)
        self._me = {**process_identity(), "host": socket.gethostname(), "purpose": self.purpose, "covers": []}
        for _ in range(3):
            tmp = f"{self.path}.{os.getpid()}.tmp"
            with open(tmp, "w") as f:
                json.dump(self._me, f)
            try:
                os.link(tmp, self.path)  # atomic: fails where a lock exists, never leaves a half-written one
            except FileExistsError:
                holder, why = self._holder()
                stale = self._stale(holder, why)
                if stale:
                    print(f"warning: taking over the stale lock {self.path}: {stale}", file=sys.stderr)
                    with contextlib.suppress(FileNotFoundError):
                        os.remove(self.path)
                    continue
                who = f"pid {holder.get('pid')} on {holder.get('host')} ({holder.get('purpose')})"
                raise GralbError(f"{os.path.dirname(self.path)} is in use by {who}: one writer at a time (its lock: "
                                 f"{self.path})") from None
            finally:
                with contextlib.suppress(FileNotFoundError):
                    os.remove(tmp)
            return self
        raise GralbError(f"could not take the lock {self.path}")

    def _stale(self, holder: dict | None, why: str) -> str:
        """Why the lock found may be taken over ('' where its holder lives, or lives on another host)."""
        import socket  # noqa: PLC0415

        if holder is None:
            return f"it cannot be read ({why})"
        if holder.get("host") != socket.gethostname():
            return ""
        processes = [holder] + [c for c in holder.get("covers", []) if isinstance(c, dict)]
        if any(holder_alive(p) for p in processes):
            return ""
        pid = holder.get("pid")
        reused = _alive(pid)
        return (f"pid {pid} ({holder.get('purpose')}) " +
                ("now belongs to another process (its start time differs)" if reused else "no longer runs"))

    def _holder(self) -> tuple[dict | None, str]:
        import json  # noqa: PLC0415

        try:
            with open(self.path) as f:
                text = f.read()
        except OSError as e:
            return None, e.strerror or str(e)
        try:
            holder = json.loads(text)
        except ValueError:
            return None, f"not JSON: {text[:60]!r}"
        if not isinstance(holder, dict) or not isinstance(holder.get("pid"), int):
            return None, f"no holder's pid in {text[:60]!r}"
        return holder, ""

    def cover(self, pids) -> None:
        """Name the processes `pids` (started by the holder) in the lock, so that it stays alive while they run."""
        import json  # noqa: PLC0415

        self._me = {**self._me, "covers": [process_identity(p) for p in pids]}
        write_text(self.path, json.dumps(self._me))

    def __exit__(self, *exc):
        try:
            os.remove(self.path)
        except FileNotFoundError:
            pass
        return False


def _alive(pid) -> bool:
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@contextlib.contextmanager
def phase(what: str, enabled: bool = True):
    """One status line on stderr for a phase that can take a while ("what ..."), and its time when it ends, so
    no minute passes in silence; nothing where disabled (--no-progress). stdout stays the command's output."""
    t0 = time.perf_counter()
    if enabled:
        print(f"{what} ...", file=sys.stderr, flush=True)
    yield
    if enabled:
        print(f"{what.split(' (')[0]}: done in {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)


class Bar:
    """Progress over `total` steps of `desc`: a tqdm bar on a terminal; elsewhere (a log file, a grid's worker
    process) a line per step on stderr ("desc: 3/8 ret=-1.2"), which a log keeps readable; nothing where
    disabled (--no-progress). `set_postfix(**shown)` adds the newest figures; iterate it like range."""

    def __init__(self, steps, total: int, desc: str, enabled: bool = True, initial: int = 0):
        self.steps, self.total, self.desc, self.enabled, self.initial = steps, total, desc, enabled, initial
        # a bar from each of a grid's worker processes would overwrite the others' on one terminal
        self.tty = enabled and sys.stderr.isatty() and multiprocessing.current_process().name == "MainProcess"
        self._tqdm = None
        self._shown = {}

    def __iter__(self):
        if self.tty:
            from tqdm import tqdm  # noqa: PLC0415 - only where a terminal shows it

            self._tqdm = tqdm(self.steps, initial=self.initial, total=self.total, desc=self.desc)
            yield from self._tqdm
            return
        for i, step in enumerate(self.steps):
            yield step
            if self.enabled:
                shown = " ".join(f"{k}={v}" for k, v in self._shown.items())
                print(f"{self.desc}: {self.initial + i + 1}/{self.total} {shown}".rstrip(), file=sys.stderr, flush=True)

    def set_postfix(self, **shown):
        self._shown = shown
        if self._tqdm is not None:
            self._tqdm.set_postfix(**shown)


def summary(doc: str) -> str:
    """A command's description: the first paragraph of its module's docstring, on one line."""
    first = (doc or "").strip().split("\n\n")[0]
    return " ".join(first.split())


def count(lo: int, hi: int):
    """An argparse type: an integer in [lo, hi] (a usage error naming the bounds otherwise)."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expects an integer, got {text!r}") from None
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"must be an integer in [{lo}, {hi}], got {value}")
        return value

    parse.__name__ = "count"
    return parse


class ArgumentParser(argparse.ArgumentParser):
    """argparse whose usage errors are a GralbError: one `error:` line and exit status 2 through `run_cli`."""

    def error(self, message):
        raise GralbError(f"{self.prog}: {message}")


_MUTED: list = []  # the saved file descriptor 2 while stderr is muted (`mute_stderr`)


def mute_stderr() -> None:
    """File descriptor 2 to /dev/null until `unmute_stderr` (threads outside Python write there too): after a
    failed write, background writer threads print their own failures, some of them later; the one error line
    is written to the real stderr when it is reported. Muting twice keeps the first saved descriptor."""
    if _MUTED:
        return
    sys.stderr.flush()
    _MUTED.append(os.dup(2))
    null = os.open(os.devnull, os.O_WRONLY)
    os.dup2(null, 2)
    os.close(null)


@contextlib.contextmanager
def stderr_held():
    """File descriptor 2 into a temporary file meanwhile: on success what was written there is passed on to the
    real stderr; on an exception it is dropped and stderr stays muted (`mute_stderr`) until the error is
    reported. For writes whose background threads print their own failures (orbax, tensorstore)."""
    import tempfile  # noqa: PLC0415

    if _MUTED:
        yield
        return
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as held:
        os.dup2(held.fileno(), 2)
        try:
            yield
        except BaseException:
            _MUTED.append(saved)
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, 2)
            os.close(null)
            raise
        sys.stderr.flush()
        os.dup2(saved, 2)
        os.close(saved)
        held.seek(0)
        text = held.read()
    if text:
        sys.stderr.write(text.decode(errors="replace"))
        sys.stderr.flush()


def unmute_stderr() -> None:
    """The real stderr back where `mute_stderr` took it (nothing where it is not muted)."""
    if not _MUTED:
        return
    sys.stderr.flush()
    saved = _MUTED.pop()
    os.dup2(saved, 2)
    os.close(saved)


def run_cli(main_fn) -> None:
    """Run main_fn(); user errors become one line on stderr and exit status 2. In a run over several processes
    (`distributed.join`) the other processes are told, and end with a line naming this one."""
    try:
        main_fn()
    except BaseException as e:
        if distributed.joined() and not (isinstance(e, SystemExit) and e.code in (0, None)):
            _end_distributed(e)
        _report(e)
    distributed.finish()


def _report(e: BaseException) -> None:
    """A single process's end after e: one line for the errors a user can act on; anything else is raised."""
    if isinstance(e, WriteError):
        sys.stdout.flush()
        # Straight to the real stderr, which stays muted for everything else: a writer thread of the failed save
        # may still print as the process ends.
        sys.stderr.flush()
        os.write(_MUTED[0] if _MUTED else 2, f"error: {e}\n".encode())
        # Orbax's and tensorboardX's writer threads of the failed write would print their own failures while
        # the interpreter shuts down (a traceback each); nothing they hold is needed: end here.
        os._exit(2)
    if isinstance(e, GralbError):
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    if isinstance(e, KeyboardInterrupt):
        print("interrupted; the last completed iteration's checkpoint is kept", file=sys.stderr)
        sys.exit(130)
    raise e


def _end_distributed(e: BaseException) -> None:
    """This process of a multi-process run failed with e: its error line, its peers told, and the process ended
    (jax's exit-time shutdown would wait for the peers, then abort with a page of logs). A collective that
    failed because a peer stopped waits for the watchdog to name that peer first."""
    if isinstance(e, (GralbError, WriteError)):
        distributed.end(str(e), 2)
    if isinstance(e, KeyboardInterrupt):
        distributed.end(f"interrupted; {distributed.RESUME_ADVICE}", 130)
    if isinstance(e, SystemExit):
        distributed.end(f"exited with status {e.code}", e.code if isinstance(e.code, int) else 2)
    text = f"{type(e).__name__}: {(str(e).splitlines() or [''])[0][:300]}"
    if any(w in text.lower() for w in ("gloo", "collective", "connection", "barrier", "deadline")):
        distributed.wait_for_peers()
        distributed.end(f"a collective with the other processes failed ({text}); {distributed.RESUME_ADVICE}", 3)
    import traceback  # noqa: PLC0415

    traceback.print_exception(e)
    distributed.end(f"failed: {text}", 1)
