"""`python tests/fault_train.py ITERATION:POINT[:hang][@PROCESS] [train arguments]`: `python -m gralb_jax.train`
with a hook that ends the process (exit status 137, as a kill -9) at POINT of that iteration's save, one of
`driver.SAVE_POINTS` or mid_row (half the metrics row written, then the stop); or full_row, where the metrics
file's writes go to /dev/full from that row on (a disk that filled up) and the process goes on; or full_save,
where from that save on no file may grow past 1 KB (RLIMIT_FSIZE: a write past it fails as on a full disk).
With :hang the process stops there without ending (a peer that stalls, for a test to kill); with @PROCESS only
the process of that id in a distributed run (GRALB_JAX_PROCESS_ID, set by gralb_jax.launch) has the hook."""

import os
import sys
import time

from gralb_jax import runtime, train
from gralb_jax.driver import SAVE_POINTS


def stop_at(spec: str):
    spec, _, process = spec.partition("@")
    iteration, point, *hang = spec.split(":")
    if point not in (*SAVE_POINTS, "mid_row", "full_row", "full_save") or hang not in ([], ["hang"]):
        raise SystemExit(f"unknown fault {spec!r}")
    if process and os.environ.get("GRALB_JAX_PROCESS_ID") != process:
        return None

    def on_event(at, it, log=None, line=None):
        if it != int(iteration):
            return
        if point == "full_save" and at == "before_save":  # no file may grow past 1 KB from this save on
            import resource

            resource.setrlimit(resource.RLIMIT_FSIZE, (1024, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
            return
        if point == "full_row" and at == "before_row":
            os.dup2(os.open("/dev/full", os.O_WRONLY), log.fileno())
            return
        if point == "mid_row" and at == "before_row":
            log.write(line[: len(line) // 2])
            log.flush()
        elif at != point:
            return
        sys.stdout.flush()
        if hang:
            while True:
                time.sleep(60)
        os._exit(137)

    return on_event


if __name__ == "__main__":
    hook = stop_at(sys.argv[1])
    runtime.run_cli(lambda: train.main(sys.argv[2:], on_event=hook))
