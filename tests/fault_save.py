"""`python tests/fault_save.py WORKDIR`: a checkpoint save of a training state's size under a file-size limit of
1 KB (RLIMIT_FSIZE: a write past it fails as on a full disk), through the entry points' `run_cli`: the one
error line, whatever orbax's and tensorstore's writer threads print as they fail."""

import resource
import sys

import numpy as np

from gralb_jax import checkpoint as ckpt
from gralb_jax import runtime


def main():
    mngr = ckpt.manager(sys.argv[1])
    rng = np.random.default_rng(0)
    state = {f"layer{i}": {"kernel": rng.normal(size=(64, 64)).astype(np.float32),
                           "bias": np.zeros(64, np.float32)} for i in range(8)}
    resource.setrlimit(resource.RLIMIT_FSIZE, (1024, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
    ckpt.save(mngr, 1, state, {"config": "tiny"})


if __name__ == "__main__":
    runtime.run_cli(main)
