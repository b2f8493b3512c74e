"""The paired model check: every trained model scored on the same recorded transitions.

    python -m experiments.model_check --env hc_disabled --runs DIR/runs [--cells grbal,mb,...]
        [--split test,validation] [--episodes 4] [--validation 8] [--out FILE] [--readme FILE]

Transitions: per test task (its switching schedule included) and per validation task (training-distribution
draws, `test_tasks.validation_tasks`, never a test task), `--episodes` episodes recorded once by a behaviour
that is no algorithm under test: MPPI planning through the env's own physics (`benchmarks.oracle_planner`'s
planner with a perfect model) with Gaussian action noise. They are regenerated bit-identically from
`--seed` on this CPU (their SHA-256 is in the output; a cached file that does not match is refused) and
cached in `--transitions` (default `results/model_check/<env>_transitions.npz`): both splits are recorded
there, whichever are scored, so every folder scored on an env shares one set.

Score: the K-step error of Eq. 1 at every step t of every recorded episode, as Algorithm 2 measures it online:
adapt on tau(t-K-M, t-K-1) (fewer at the start of an episode: the partial windows), predict each of the next K
transitions tau(t-K, t-1) teacher-forced, and average the squared error of the predicted state change over
the observation entries, each scaled by the spread of that entry's change in the recorded set (an entry that
never changes there is left out). One scale for
every model, so errors compare across algorithms (each model's own normaliser differs). Models: every run in
`--runs` (a folder of training workdirs: a grid's `runs/` or an ablation's), all seeds of each; GrBAL before
(`:pre`) and after its step, MB as MB and as MB+DE, ReBAL after its window.

Beside it, what the planner relies on: the open-loop H-step error (H the test planner's horizon). At every start
step t with a full window behind and the horizon inside the episode, adapt on tau(t-M, t-1) as Algorithm 2 does
before it plans, then predict s_{t+1} .. s_{t+H} from s_t under the episode's own actions, each prediction fed
back (no teacher forcing), and average the squared state errors over the H steps, in the same common scale. It is
scored on the recorded set and, where a run kept them (`experiments.reproduce` does, `episodes_<cell>.npz`), on
each model's own evaluation episodes, the states its own plans visited, with their returns beside it (`own`). A
prediction that overflows counts as ERROR_CEILING, and the share of such steps is reported.

Statistics: per seed, the geometric mean error over the windows of a group (full windows: M past and K future
transitions; partial: fewer than M past); across two models, the ratio of geometric means with a 95% interval
over seeds (Welch on the log, the models' seeds independent), paired by construction on the transitions (every
model sees the same windows, so the windows' difficulty cancels); within one checkpoint (GrBAL after / before,
MB+DE / MB) the per-seed ratio with a paired t interval.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
import zipfile

import jax
import jax.numpy as jnp
import numpy as np
from scipy import stats

from gralb_jax import envs, experiment, planners, runtime, test_tasks
from gralb_jax.algorithms.model_based.update_rules import adapt_or_keep
from gralb_jax.errors import GralbError
from gralb_jax.numerics import over_seeds
from gralb_jax.transitions import Transitions

# The behaviour: MPPI through the true physics, with this much Gaussian noise on every action.
BEHAVIOUR = dict(num_samples=32, horizon=6, noise_std=0.5, temperature=0.1, action_noise=0.3)


def task_set(env: envs.Env, episode_length: int, validation: int, splits) -> dict:
    """{name: (split, Task)}: the test tasks ("test") and `validation` validation tasks ("validation")."""
    out = {}
    if "test" in splits:
        for letter, (_, task) in sorted(env.test_tasks(episode_length).items()):
            out[letter] = ("test", task)
    if "validation" in splits:
        for name, (_, task) in test_tasks.validation_tasks(env, validation).items():
            out[name] = ("validation", task)
    return out


def record(env: envs.Env, tasks: list, episodes: int, episode_length: int, seed: int, behaviour=None) -> dict:
    """`episodes` episodes per task of the behaviour (default BEHAVIOUR): {"obs", "act", "next_obs"}
    [len(tasks) * episodes, T, ...] in (task, episode) order."""
    b = behaviour or BEHAVIOUR
    cfg = planners.PlannerConfig(kind="mppi", num_samples=b["num_samples"], horizon=b["horizon"],
                                 temperature=b["temperature"], temperature_scale="std", noise_std=b["noise_std"])

    def true_model(state, obs, act):
        nxt = env.step(state, act)
        return nxt.obs, nxt

    def episode(key, task):
        k_reset, k_steps = jax.random.split(key)
        s = env.reset(k_reset, task)

        def control(c, k):
            s, mean = c
            k_plan, k_noise = jax.random.split(k)
            a, mean, _ = planners.plan(k_plan, cfg, true_model, env.reward, s.obs, s, mean)
            a = jnp.clip(a + b["action_noise"] * jax.random.normal(k_noise, a.shape), -1.0, 1.0)
            nxt = env.step(s, a)
            return (nxt, mean), (s.obs, a, nxt.obs)

        init = (s, planners.init_plan(cfg, env.action_size))
        return jax.lax.scan(control, init, jax.random.split(k_steps, episode_length))[1]

    batch = jax.tree.map(lambda *xs: jnp.stack([x for x in xs for _ in range(episodes)]), *tasks)
    keys = jax.random.split(jax.random.PRNGKey(seed), len(tasks) * episodes)
    obs, act, nxt = jax.device_get(jax.jit(jax.vmap(episode))(keys, batch))
    return {"obs": np.asarray(obs, np.float32), "act": np.asarray(act, np.float32),
            "next_obs": np.asarray(nxt, np.float32)}


def digest(data: dict) -> str:
    h = hashlib.sha256()
    for k in ("obs", "act", "next_obs"):
        h.update(np.ascontiguousarray(data[k]).tobytes())
    return h.hexdigest()


def delta_scale(data: dict) -> np.ndarray:
    """[O] the spread of each observation entry's change over the recorded set: the common error scale; inf
    for an entry that never changes there (the planar cheetah's com y), which the error leaves out."""
    d = (data["next_obs"] - data["obs"]).reshape(-1, data["obs"].shape[-1]).astype(np.float64)
    sd = d.std(0)
    return np.where(sd > 1e-6 * max(float(np.median(sd)), 1e-12), sd, np.inf).astype(np.float32)


def windows_at(data, M: int, K: int):
    """Per episode and end step e = 1..T: the adaptation window tau(e-K-M, e-K-1) and the scored window
    tau(e-K, e-1), as Transitions [N, T, M, ...] and [N, T, K, ...], masked where the episode has not begun."""
    obs, act, nxt = (jnp.asarray(data[k]) for k in ("obs", "act", "next_obs"))
    N, T = obs.shape[:2]
    W = M + K

    def pad(x):
        return jnp.concatenate([jnp.zeros((N, W) + x.shape[2:], x.dtype), x], axis=1)

    e = jnp.arange(1, T + 1)
    idx = e[:, None] - W + jnp.arange(W)[None, :]  # [T, W] in episode steps; < 0 before the episode
    mask = jnp.broadcast_to((idx >= 0).astype(jnp.float32), (N, T, W))
    take = lambda x: pad(x)[:, idx + W]  # noqa: E731  [N, T, W, ...]
    win = Transitions(take(obs), take(act), take(nxt), mask)
    return win[:, :, :M], win[:, :, M:]


def make_scorer(learner, M: int, K: int, scale, adapt: bool = True):
    """score(params, norm, past [N, T, M], future [N, T, K]) -> [N, T] K-step errors in the common scale,
    after adapting on `past` (adapt=False: the unadapted model)."""
    inv = jnp.where(jnp.isfinite(scale), 1.0 / jnp.asarray(scale), 0.0)
    entries = jnp.maximum(jnp.sum(inv > 0), 1)

    def one(params, norm, past, future):
        model = adapt_or_keep(learner, params, norm, past) if adapt else learner.unadapted(params)

        def step(carry, x):
            obs, act, nxt, m = x
            pred, new = learner.predict(model.theta, norm, carry, obs, act)
            carry = jax.tree.map(lambda a, b: jnp.where(m > 0, a, b), new, carry)
            err = jnp.sum(jnp.square((pred - nxt) * inv)) / entries
            return carry, err

        _, err = jax.lax.scan(step, model.carry, (future.obs, future.act, future.next_obs, future.mask))
        return jnp.sum(err * future.mask) / jnp.maximum(jnp.sum(future.mask), 1.0)

    per_t = jax.vmap(one, in_axes=(None, None, 0, 0))

    def score(params, norm, past, future):
        return jax.lax.map(lambda pf: per_t(params, norm, *pf), (past, future))

    return score


def open_loop_windows(data, M: int, H: int):
    """Per episode and start step t = 0..T-1: the adaptation window tau(t-M, t-1) (Transitions [N, T, M, ...],
    masked before the episode began), the state s_t [N, T, O], the episode's next H actions a_t..a_{t+H-1}
    [N, T, H, A] and states s_{t+1}..s_{t+H} [N, T, H, O] (the last steps' beyond the episode repeat its end;
    `open_loop_steps` leaves them out)."""
    obs, act, nxt = (jnp.asarray(data[k]) for k in ("obs", "act", "next_obs"))
    N, T = obs.shape[:2]
    t = jnp.arange(T)
    back = t[:, None] - M + jnp.arange(M)[None, :]  # [T, M]
    pad = lambda x: jnp.concatenate([jnp.zeros((N, M) + x.shape[2:], x.dtype), x], axis=1)  # noqa: E731
    past = Transitions(pad(obs)[:, back + M], pad(act)[:, back + M], pad(nxt)[:, back + M],
                       jnp.broadcast_to((back >= 0).astype(jnp.float32), (N, T, M)))
    ahead = jnp.minimum(t[:, None] + jnp.arange(H)[None, :], T - 1)  # [T, H]
    return past, obs, act[:, ahead], nxt[:, ahead]


def open_loop_steps(T: int, M: int, K: int, H: int) -> np.ndarray:
    """[T] start steps the open-loop error scores: a full window behind (t >= M + K, as the K-step error's full
    windows) and the whole horizon inside the episode (t + H <= T)."""
    t = np.arange(T)
    return (t >= M + K) & (t + H <= T)


def make_open_loop_scorer(learner, scale, adapt: bool = True):
    """score(params, norm, past [N, T, M], obs0 [N, T, O], acts [N, T, H, A], targets [N, T, H, O]) -> [N, T]:
    the open-loop H-step error the planner relies on. At each start step: adapt on `past` as Algorithm 2 does
    before planning (adapt=False: the unadapted model), predict H states from obs0 under `acts` with the
    model's own step (each prediction fed back, no teacher forcing), and average over the H predictions the
    squared error of the predicted state, each entry in the common scale."""
    inv = jnp.where(jnp.isfinite(scale), 1.0 / jnp.asarray(scale), 0.0)
    entries = jnp.maximum(jnp.sum(inv > 0), 1)

    def one(params, norm, past, obs0, acts, targets):
        model = adapt_or_keep(learner, params, norm, past) if adapt else learner.unadapted(params)

        def step(c, x):
            o, carry = c
            a, target = x
            pred, carry = learner.predict(model.theta, norm, carry, o, a)
            return (pred, carry), jnp.sum(jnp.square((pred - target) * inv)) / entries

        _, err = jax.lax.scan(step, (obs0, model.carry), (acts, targets))
        return jnp.mean(err)

    per_t = jax.vmap(one, in_axes=(None, None, 0, 0, 0, 0))

    def score(params, norm, past, obs0, acts, targets):
        return jax.lax.map(lambda x: per_t(params, norm, *x), (past, obs0, acts, targets))

    return score


def variants_of(exp) -> dict:
    """{variant: (experiment, adapt)} scored of one run: grbal and grbal:pre, mb and mbde, rebal."""
    variants = {exp.cfg.algo: (exp, True)}
    if exp.cfg.algo == "grbal":
        variants["grbal:pre"] = (exp, False)
    if exp.cfg.algo == "mb":
        variants["mbde"] = (experiment.for_test_time(exp, "mbde"), True)
    return variants


def score_run(exp, state, data, scale, M: int, K: int, open_loop: int = 0) -> dict:
    """{variant: [S, N, T] K-step errors} of one run's checkpoint on the recorded set (`variants_of`); with
    open_loop = H > 0 also {variant + "@open": [S, N, T] open-loop H-step errors} (by start step)."""
    past, future = windows_at(data, M, K)
    out = {}
    for name, (e, adapt) in variants_of(exp).items():
        fn = over_seeds(make_scorer(e.learner, M, K, scale, adapt), in_axes=(0, 0, None, None))
        out[name] = np.asarray(jax.device_get(jax.jit(fn)(state.params, state.norm, past, future)), np.float64)
    if open_loop:
        windows = open_loop_windows(data, M, open_loop)
        for name, (e, adapt) in variants_of(exp).items():
            fn = over_seeds(make_open_loop_scorer(e.learner, scale, adapt), in_axes=(0, 0, None, None, None, None))
            out[name + "@open"] = np.asarray(jax.device_get(jax.jit(fn)(state.params, state.norm, *windows)),
                                             np.float64)
    return out


def score_own(e, adapt: bool, state, episodes: dict, scale, M: int, K: int, H: int) -> dict:
    """One model scored on its own evaluation episodes (`episodes`: each field [S, N, T, ...], seed s's
    episodes for seed s's model): {"kstep", "open_loop"} [S, N, T] errors (by end step, as the recorded set's
    K-step error, and by start step)."""
    def kstep(params, norm, data):
        return make_scorer(e.learner, M, K, scale, adapt)(params, norm, *windows_at(data, M, K))

    def open_(params, norm, data):
        return make_open_loop_scorer(e.learner, scale, adapt)(params, norm, *open_loop_windows(data, M, H))

    data = {k: jnp.asarray(episodes[k]) for k in ("obs", "act", "next_obs")}
    return {name: np.asarray(jax.device_get(jax.jit(over_seeds(fn))(state.params, state.norm, data)), np.float64)
            for name, fn in (("kstep", kstep), ("open_loop", open_))}


def own_groups(episodes: dict, errors: dict, T: int, M: int, K: int, H: int, reward_fn=None) -> dict:
    """{task: {"return", "kstep", "open_loop"}: [S] per-seed values} of a model on its own episodes: the mean
    return of the task's episodes, and the geometric mean errors over its full K-step windows and its
    scored open-loop start steps. An episode whose physics diverged is left out of the errors."""
    tasks = np.asarray(episodes["tasks"]).astype(str)
    ok = ~np.asarray(episodes["diverged"]).any(-1)  # [S, N]
    full_k = groups(T, M, K)["full"]
    full_o = open_loop_steps(T, M, K, H)
    out = {}
    for task in dict.fromkeys(tasks.tolist()):
        of = (tasks == task)[None, :] & ok  # [S, N]
        entry = {"return": np.asarray(episodes["reward"], np.float64).sum(-1)[:, tasks == task].mean(1).tolist()}
        for name, steps in (("kstep", full_k), ("open_loop", full_o)):
            v = log_error(errors[name])
            sel = of[:, :, None] & steps[None, None, :]
            entry[name] = np.exp((v * sel).sum((1, 2)) / np.maximum(sel.sum((1, 2)), 1)).tolist()
            entry[f"{name}_nonfinite"] = (((~np.isfinite(errors[name])) & sel).sum((1, 2))
                                          / np.maximum(sel.sum((1, 2)), 1)).tolist()
        out[task] = entry
    return out


def groups(T: int, M: int, K: int) -> dict:
    """[T] masks over end steps e = 1..T: full windows (M past, K future) and partial ones (K future, < M past)."""
    e = np.arange(1, T + 1)
    return {"full": e >= M + K, "partial": (e >= K + 1) & (e < M + K)}


# An error that is not finite (an open-loop prediction that overflowed: a model fed its own predictions can
# diverge) counts as this much, the dataset's bound on any observation squared: the geometric mean then says a
# model diverged instead of becoming NaN, or forgetting the windows where it did.
ERROR_CEILING = 1e12


def log_error(err: np.ndarray) -> np.ndarray:
    """log of errors, non-finite ones at ERROR_CEILING and all within [1e-12, ERROR_CEILING]."""
    e = np.where(np.isfinite(err), err, ERROR_CEILING)
    return np.log(np.clip(e, 1e-12, ERROR_CEILING))


def geo(err: np.ndarray, sel: np.ndarray) -> np.ndarray:
    """[S] per-seed geometric mean of err [S, N, T] over the selected (episode, step) windows (`log_error`)."""
    v = log_error(err)
    return np.exp((v * sel).sum((1, 2)) / sel.sum())


def ratio_ci(a: np.ndarray, b: np.ndarray, paired: bool) -> tuple[float, float, float]:
    """Ratio of the geometric means of per-seed values a / b with a 95% interval (paired t or Welch on the log)."""
    la, lb = np.log(a), np.log(b)
    if paired:
        d = la - lb
        if len(d) < 2:
            return float(np.exp(d.mean())), math.nan, math.nan
        h = stats.t.ppf(0.975, len(d) - 1) * d.std(ddof=1) / math.sqrt(len(d))
        return float(np.exp(d.mean())), float(np.exp(d.mean() - h)), float(np.exp(d.mean() + h))
    if len(la) < 2 or len(lb) < 2:
        return float(np.exp(la.mean() - lb.mean())), math.nan, math.nan
    va, vb = la.var(ddof=1) / len(la), lb.var(ddof=1) / len(lb)
    df = (va + vb) ** 2 / max(va**2 / (len(la) - 1) + vb**2 / (len(lb) - 1), 1e-300)
    h = stats.t.ppf(0.975, df) * math.sqrt(va + vb)
    m = la.mean() - lb.mean()
    return float(np.exp(m)), float(np.exp(m - h)), float(np.exp(m + h))


def read_transitions(path: str) -> tuple[dict, dict]:
    """(arrays, {"meta", "sha256"}) of a recorded set's file; a file that is not one (truncated, empty, another
    kind, without its metadata) is one line naming it."""
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in ("obs", "act", "next_obs")}
            saved = json.loads(str(z["meta"]))
        if not isinstance(saved, dict) or not {"meta", "sha256"} <= set(saved):
            raise ValueError("no recorded settings")
    except (OSError, ValueError, KeyError, EOFError, TypeError, zipfile.BadZipFile) as e:
        raise GralbError(f"--transitions {path} is not a recorded set of transitions ({e.__class__.__name__}: "
                         f"{str(e)[:80]}): delete it to record them again") from None
    return data, saved


def load_or_record(path: str, env, tasks: dict, episodes: int, T: int, seed: int, log=print, behaviour=None) -> dict:
    """The recorded transitions of `tasks`, from `path` if it holds them (checked against a fresh digest of
    its arrays and its recorded settings), else recorded now and saved there."""
    behaviour = behaviour or BEHAVIOUR
    meta = {"tasks": list(tasks), "episodes": episodes, "episode_length": T, "seed": seed, "behaviour": behaviour}
    if os.path.isdir(path):
        raise GralbError(f"--transitions {path} is a folder; name the recorded set's .npz file")
    if os.path.exists(path):
        data, saved = read_transitions(path)
        if saved["meta"] != json.loads(json.dumps(meta)) or saved["sha256"] != digest(data):
            raise GralbError(f"{path} holds other or damaged transitions (settings or SHA-256 differ): delete it to "
                             "record them again")
        return data
    t0 = time.perf_counter()
    data = record(env, [task for _, task in tasks.values()], episodes, T, seed, behaviour)
    log(f"recorded {data['obs'].shape[0]} episodes of {T} steps in {time.perf_counter() - t0:.0f} s")
    tmp = f"{path}.tmp{os.getpid()}.npz"
    try:
        np.savez_compressed(tmp, **data, meta=json.dumps({"meta": meta, "sha256": digest(data)}))
        os.replace(tmp, path)
    except OSError as e:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise GralbError(f"could not write {path}: {e.strerror or e}") from None
    return data


def check(env_name: str, runs_dir: str, cells, splits, episodes: int, validation: int, seed: int,
          transitions: str, log=print, behaviour=None) -> dict:
    """Score every run of `runs_dir` for env_name on the recorded transitions; the results dict."""
    env = envs.make(env_name)
    names = sorted(d for d in os.listdir(runs_dir) if os.path.isdir(os.path.join(runs_dir, d, "checkpoints")))
    runs = {}
    for d in names:
        name = d.split("__", 1)[1] if "__" in d else d
        if cells and name not in cells:
            continue
        _, _, cfg = experiment.saved_config(os.path.join(runs_dir, d))
        if cfg.env == env_name and cfg.algo in ("grbal", "rebal", "mb", "mbde"):
            runs[name] = (os.path.join(runs_dir, d), cfg)
    if not runs:
        raise GralbError(f"no {env_name} model-based run with a checkpoint in {runs_dir}"
                         + (f" among cells {sorted(cells)}" if cells else ""))
    T = experiment.eval_episode_length(next(iter(runs.values()))[1])
    # Both splits are recorded (one set per env, shared by every folder scored on it); `splits` are scored.
    tasks = task_set(env, T, validation, ("test", "validation"))
    data = load_or_record(transitions, env, tasks, episodes, T, seed, log, behaviour)
    scale = delta_scale(data)
    split_of = np.repeat([s for s, _ in tasks.values()], episodes)
    task_of = np.repeat(list(tasks), episodes)
    result = {"env": env_name, "runs": runs_dir, "transitions": os.path.relpath(transitions), "sha256": digest(data),
              "episodes": episodes, "episode_length": T, "splits": list(splits),
              "tasks": {k: s for k, (s, _) in tasks.items() if s in splits},
              "behaviour": behaviour or BEHAVIOUR, "card": jax.devices()[0].device_kind, "code": runtime.code_version(),
              "models": {}}
    for name, (workdir, _) in runs.items():
        t0 = time.perf_counter()
        exp, state = experiment.load(workdir)
        M, K, H = exp.cfg.learner.M, exp.cfg.learner.K, exp.cfg.planner.horizon
        scores = score_run(exp, state, data, scale, M, K, open_loop=H)
        variants = variants_of(exp)
        for variant, err in ((v, e) for v, e in scores.items() if not v.endswith("@open")):
            key = f"{name}:pre" if variant == "grbal:pre" else ("mbde" if variant == "mbde" and name == "mb" else
                                                              f"{name}:de" if variant == "mbde" else name)
            entry = {"run": name, "variant": variant, "seeds": list(exp.seeds), "M": M, "K": K, "H": H, "groups": {},
                     "open_loop": {}}
            opened, steps = scores[variant + "@open"], open_loop_steps(T, M, K, H)
            for split in splits:
                sel = (split_of == split)[:, None] & steps[None, :]
                entry["open_loop"][split] = geo(opened, sel.astype(np.float64)).tolist()
                entry["open_loop"][f"{split}/nonfinite"] = float((~np.isfinite(opened[:, sel])).mean())
            for letter in (k for k, (s, _) in tasks.items() if s in splits):
                sel = (task_of == letter)[:, None] & steps[None, :]
                entry["open_loop"][letter] = geo(opened, sel.astype(np.float64)).tolist()
            own = os.path.join(workdir, f"episodes_{key}.npz")
            if ":" not in key and os.path.exists(own):  # the model's own evaluation episodes (experiments.reproduce)
                try:
                    with np.load(own, allow_pickle=False) as z:
                        episodes = {k: z[k] for k in z.files}
                    missing = {"tasks", "obs", "act", "next_obs", "reward", "diverged"} - set(episodes)
                    if missing:
                        raise KeyError(f"no {sorted(missing)}")
                except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
                    raise GralbError(f"{own} is not a run's evaluated episodes ({e.__class__.__name__}): delete it, "
                                     "or rerun the cell to write it again") from None
                if episodes["obs"].shape[0] != len(exp.seeds) or episodes["obs"].shape[2] != T:
                    raise GralbError(f"{own}: {episodes['obs'].shape[0]} seeds of {episodes['obs'].shape[2]} steps, "
                                     f"not the run's {len(exp.seeds)} of {T}")
                e, adapt = variants[variant]
                entry["own"] = own_groups(episodes, score_own(e, adapt, state, episodes, scale, M, K, H), T, M, K, H)
            for g, gmask in groups(T, M, K).items():
                for split in splits:
                    sel = (split_of == split)[:, None] & gmask[None, :]
                    entry["groups"][f"{split}/{g}"] = geo(err, sel.astype(np.float64)).tolist()
                for letter in (k for k, (s, _) in tasks.items() if s in splits):
                    sel = (task_of == letter)[:, None] & gmask[None, :]
                    entry["groups"][f"{letter}/{g}"] = geo(err, sel.astype(np.float64)).tolist()
            entry["per_step"] = {split: np.exp(log_error(err[:, split_of == split]).mean((0, 1))).tolist()
                                 for split in splits}
            result["models"][key] = entry
        log(f"{name}: scored {len(exp.seeds)} seeds in {time.perf_counter() - t0:.0f} s")
    return result


def comparisons(result: dict) -> list[tuple[str, str, bool]]:
    """(a, b, paired) pairs the table reports: GrBAL and the others against MB, and each step against no step."""
    models = result["models"]
    out = []
    for a, b, paired in (("grbal", "mb", False), ("grbal:pre", "mb", False), ("grbal", "grbal:pre", True),
                         ("mbde", "mb", True), ("rebal", "mb", False), ("grbal", "mbde", False),
                         ("grbal", "rebal", False)):
        if a in models and b in models:
            out.append((a, b, paired))
    for name in models:  # each run's step against no step, on the same checkpoint
        for other in (f"{name}:pre", f"{name}:de"):
            if other in models and (name, other, True) not in out and (other, name, True) not in out:
                out.append((name, other, True) if other.endswith(":pre") else (other, name, True))
    if "reference" in models:  # ablation runs: each change against the reference meta-model
        out += [(name, "reference", False) for name in models if name.startswith("ref_") and ":" not in name
                or name == "grbal"]
    if "mb" in models:  # ablation runs: the reference meta-model and the chosen ones against MB
        out += [(name, "mb", False) for name in ("reference", "ref_batch_inputs") if name in models]
    if "mb_all_inputs" in models and "mb" in models:
        out.append(("mb", "mb_all_inputs", False))
    return out


def table(result: dict, group: str | None = None) -> list[str]:
    """Markdown rows: every model's geometric mean error per split (group None), or the ratios of
    `comparisons` on one split."""
    splits = sorted({k.split("/")[0] for m in result["models"].values() for k in m["groups"]
                     if k.split("/")[0] in ("test", "validation")})
    lines = ["| model | seeds | " + " | ".join(f"{s}, full windows | {s}, partial windows" for s in splits) + " |",
             "| --- | --- | " + " | ".join("--- | ---" for _ in splits) + " |"]

    def cell(v):
        v = np.asarray(v)
        if len(v) < 2:
            return f"{v.mean():.4f}"
        lv = np.log(v)
        h = stats.t.ppf(0.975, len(v) - 1) * lv.std(ddof=1) / math.sqrt(len(v))
        return f"{np.exp(lv.mean()):.4f} [{np.exp(lv.mean() - h):.4f}, {np.exp(lv.mean() + h):.4f}]"

    if group is None:
        for name, m in result["models"].items():
            lines.append(f"| {name} | {len(m['seeds'])} | " + " | ".join(
                f"{cell(m['groups'][f'{s}/full'])} | {cell(m['groups'][f'{s}/partial'])}" for s in splits) + " |")
        return lines
    lines = [f"| ratio of geometric mean errors ({group} split) | full windows | partial windows | interval |",
              "| --- | --- | --- | --- |"]
    for a, b, paired in comparisons(result):
        ma, mb = result["models"][a], result["models"][b]
        row = []
        for g in ("full", "partial"):
            r, lo, hi = ratio_ci(np.asarray(ma["groups"][f"{group}/{g}"]), np.asarray(mb["groups"][f"{group}/{g}"]), paired)
            row.append(f"{r:.3f} [{lo:.3f}, {hi:.3f}]")
        lines.append(f"| {a} / {b} | {row[0]} | {row[1]} | {'paired t over seeds' if paired else 'Welch over seeds'} |")
    return lines


def main(argv=None):
    p = runtime.ArgumentParser(prog="python -m experiments.model_check", description=runtime.summary(__doc__))
    p.add_argument("--env", required=True)
    p.add_argument("--runs", required=True, help="a folder of training workdirs (a grid's or an ablation's runs/)")
    p.add_argument("--cells", default="", help="comma-separated run names to score (default: every model-based run)")
    p.add_argument("--split", default="test,validation", help="test, validation or both")
    p.add_argument("--episodes", type=int, default=4, help="recorded episodes per task")
    p.add_argument("--validation", type=int, default=8, help="validation tasks")
    p.add_argument("--seed", type=int, default=0, help="seed of the recorded transitions")
    p.add_argument("--transitions", default=None, help="the recorded set's file "
                   "(default: results/model_check/<env>_transitions.npz)")
    p.add_argument("--out", default=None, help="results file (default: next to --runs, model_check_<env>.json)")
    args = p.parse_args(argv)
    splits = [s.strip() for s in args.split.split(",") if s.strip()]
    if not splits or any(s not in ("test", "validation") for s in splits):
        raise GralbError(f"--split {args.split!r}: give test, validation or test,validation")
    if args.episodes < 1 or args.validation < 0 or ("validation" in splits and args.validation < 1):
        raise GralbError("--episodes must be at least 1 and --validation at least 1 with the validation split")
    if args.env not in envs.SIMULATED_ENVS:
        raise GralbError(f"unknown env {args.env!r}; choose from {list(envs.SIMULATED_ENVS)}")
    if not os.path.isdir(args.runs):
        raise GralbError(f"--runs {args.runs!r} is not a folder")
    base = os.path.dirname(os.path.abspath(args.runs))
    transitions = args.transitions or os.path.join("results", "model_check", f"{args.env}_transitions.npz")
    out = args.out or os.path.join(base, f"model_check_{args.env}.json")
    if args.transitions is None:
        os.makedirs(os.path.dirname(transitions), exist_ok=True)
    runtime.check_output_file(transitions, "--transitions")
    runtime.check_output_file(out, "--out")
    if os.path.exists(transitions):
        read_transitions(transitions)  # a damaged set ends here, before any model is scored
    runtime.setup()
    cells = {c.strip() for c in args.cells.split(",") if c.strip()}
    result = check(args.env, args.runs, cells, splits, args.episodes, args.validation, args.seed, transitions)
    runtime.write_json(out, result, indent=None)
    print("\n".join(table(result)) + "\n")
    for g in splits:
        print("\n".join(table(result, g)) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    runtime.run_cli(main)
