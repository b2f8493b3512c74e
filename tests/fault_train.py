"""`python tests/fault_train.py ITERATION:POINT [train arguments]`: `python -m gralb_jax.train` with a hook
that ends the process (exit status 137, as a kill -9) at POINT of that iteration's save, one of
`driver.SAVE_POINTS` or mid_row (half the metrics row written, then the stop); or full_row, where the metrics
file's writes go to /dev/full from that row on (a disk that filled up) and the process goes on; or full_save,
where from that save on no file may grow past 1 KB (RLIMIT_FSIZE: a write past it fails as on a full disk)."""

import os
import sys

from gralb_jax import runtime, train
from gralb_jax.driver import SAVE_POINTS


def stop_at(spec: str):
    iteration, point = spec.split(":")
    if point not in (*SAVE_POINTS, "mid_row", "full_row", "full_save"):
        raise SystemExit(f"unknown save point {point!r}")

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
        os._exit(137)

    return on_event


if __name__ == "__main__":
    hook = stop_at(sys.argv[1])
    runtime.run_cli(lambda: train.main(sys.argv[2:], on_event=hook))
