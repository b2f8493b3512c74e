"""The same MPPI planner in PyTorch (same MLP, sample count and horizon): the peer a user would
otherwise pick. Eager, and torch.compile with CUDA graphs ("reduce-overhead") on a GPU."""

from __future__ import annotations

import statistics
import time


def bench_torch_mppi(obs_size, action_size, hidden, num_samples, horizon, batch, repeats=20, dtype="float32"):
    """Median ms per control step for eager and compiled PyTorch MPPI; {} rows with reasons if unavailable.

    dtype "bfloat16" ("float16") runs the MLP's weights and matmuls in bf16 (fp16); states, returns and
    the MPPI average stay float32, as our planner's `model_dtype` does."""
    try:
        import torch
    except ImportError:
        return {"torch": "not installed"}
    dev = "cuda" if torch.cuda.is_available() else "cpu"
    torch.backends.cuda.matmul.allow_tf32 = True  # same default matmul precision as JAX on GPU (TF32)
    sizes = [obs_size + action_size, *hidden, obs_size]
    layers = []
    for a, b in zip(sizes[:-1], sizes[1:], strict=True):
        layers += [torch.nn.Linear(a, b), torch.nn.ReLU()]
    mdt = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}[dtype]
    net = torch.nn.Sequential(*layers[:-1]).to(dev, mdt)

    def plan(obs, mean):
        # obs [B, O], mean [B, H, A]
        eps = 0.5 * torch.randn(batch, num_samples, horizon, action_size, device=dev)
        acts = torch.clamp(mean[:, None] + eps, -1, 1)
        x = obs[:, None].expand(batch, num_samples, obs_size)
        ret = torch.zeros(batch, num_samples, device=dev)
        for t in range(horizon):
            a = acts[:, :, t]
            nxt = x + net(torch.cat([x, a], -1).to(mdt)).float()
            ret = ret + (nxt[..., -3] - x[..., -3]) / 0.01 - 0.05 * (a * a).sum(-1)
            x = nxt
        w = torch.softmax(ret - ret.max(-1, keepdim=True).values, -1)
        return torch.einsum("bn,bnha->bha", w, acts)

    obs = torch.randn(batch, obs_size, device=dev)
    mean = torch.zeros(batch, horizon, action_size, device=dev)

    def timeit(fn):
        with torch.no_grad():
            for _ in range(3):
                fn(obs, mean)
            if dev == "cuda":
                torch.cuda.synchronize()
            runs = []
            for _ in range(repeats):
                t = time.perf_counter()
                fn(obs, mean)
                if dev == "cuda":
                    torch.cuda.synchronize()
                runs.append(time.perf_counter() - t)
        return 1e3 * statistics.median(runs)

    out = {"torch_version": torch.__version__, "torch_device": dev, "torch_dtype": dtype, "torch_eager_ms": timeit(plan)}
    try:
        t0 = time.perf_counter()
        compiled = torch.compile(plan, mode="reduce-overhead")
        out["torch_compiled_ms"] = timeit(compiled)
        out["torch_compile_s"] = time.perf_counter() - t0
    except Exception as e:  # inductor may be missing a compiler on some machines
        out["torch_compiled"] = f"failed: {type(e).__name__}: {str(e)[:200]}"
    return out
