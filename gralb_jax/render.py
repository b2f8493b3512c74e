"""Pictures of a task: `python -m gralb_jax.render --env ENV --task LETTER [--checkpoint DIR]`.

Rolls out the env on a test task (with a checkpoint: Algorithm 2 with the trained model and the
test-time planner; without: random actions) and writes a GIF rendered headless by MuJoCo's
renderer (MUJOCO_GL=egl by default). The disabled joint's or crippled leg's geoms are drawn red
in the frames where that task segment is active; the arm's object turns red under a force.
"""

from __future__ import annotations

import os

# An entry point: MuJoCo picks its OpenGL backend when `mujoco` is first imported, so the headless
# default (EGL) must be in place before that import.
os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from gralb_jax import envs, experiment, runtime  # noqa: E402
from gralb_jax.algorithms.model_based.online import make_rollout  # noqa: E402
from gralb_jax.errors import GralbError  # noqa: E402
from gralb_jax.policy_gradient import make_policy_rollout  # noqa: E402

RED = np.array([0.9, 0.1, 0.1, 1.0], np.float32)


def rollout_qpos(env, task, steps: int, key, checkpoint: str | None):
    """qpos [steps + 1, nq] of one episode on `task`."""
    if checkpoint:
        exp, state = experiment.load(checkpoint)
        cfg = exp.cfg
        if exp.env.name != env.name:
            raise GralbError(f"checkpoint was trained on {cfg.env}, not on this env")
        if cfg.num_seeds != 1:
            raise GralbError(f"{checkpoint} holds {cfg.num_seeds} seeds; render a single-seed run")
        state = jax.tree.map(lambda x: x[0], state)
        # Re-run the episode with qpos recorded: the rollouts return observations only, so replay their actions.
        if exp.model_free:  # the policy's mean action (MAML-RL: its unadapted policy)
            roll = jax.jit(make_policy_rollout(env, exp.policy, steps), static_argnums=4)
            actions = jnp.clip(roll(key, state.params, state.obs_norm, task, True).act, -1.0, 1.0)
        else:  # Algorithm 2
            roll = jax.jit(make_rollout(env, exp.learner, cfg.planner, exp.learner.M, exp.learner.K, steps))
            actions = roll(key, state.params, state.norm, task, jnp.bool_(False)).act
        key_reset = jax.random.split(key)[0]
    else:
        key_reset, key_act = jax.random.split(key)
        actions = jax.random.uniform(key_act, (steps, env.action_size), minval=-1.0, maxval=1.0)

    def body(s, a):
        s = env.step(s, a)
        return s, s.data.qpos

    s0 = env.reset(key_reset, task)
    _, qpos = jax.jit(lambda s, a: jax.lax.scan(body, s, a))(s0, actions)
    return np.concatenate([np.asarray(s0.data.qpos)[None], np.asarray(qpos)])


def tracking_camera(m) -> mujoco.MjvCamera:
    """A camera that follows the robot's first body (the torso, or the arm's base) from the side, at a fixed
    distance and a fixed height above it: the robot stays in the frame and the view never drops to the floor."""
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
    cam.trackbodyid = 1
    cam.distance = float(np.clip(12.0 * m.stat.meansize, 2.5, 5.0))  # hc 2.9 m, the ant 3.6 m, the arm 2.5 m
    cam.elevation = -20.0  # degrees: a little above the body, looking down at it
    cam.azimuth = 90.0  # from the side of the x axis, along which the walkers move
    return cam


def render_gif(env, task, qpos, out: str, width=320, height=240, every=2, fps=25) -> int:
    """Write frames of qpos [T, nq] under `task` to a GIF; returns the number of frames."""
    from PIL import Image

    m = env._build_mj_model()
    base_rgba = m.geom_rgba.copy()
    d = mujoco.MjData(m)
    frames = []
    params0 = task.at(jnp.int32(0))
    env.apply_task_to_mj_model(m, params0)  # geometry and terrain of the first segment
    renderer = mujoco.Renderer(m, height, width)
    cam = tracking_camera(m)
    try:
        for t in range(0, len(qpos), every):
            params = task.at(jnp.int32(t))
            for f in env.task_model_fields:
                if f != "hfield_data":  # the terrain is uploaded once, above
                    getattr(m, f)[:] = np.asarray(getattr(env._apply_task(env.model, params), f))
            m.geom_rgba[:] = base_rgba
            m.geom_rgba[env.highlight_geoms(m, params)] = RED
            d.qpos[:] = qpos[t]
            mujoco.mj_forward(m, d)
            renderer.update_scene(d, camera=cam)
            frames.append(Image.fromarray(renderer.render()))
    finally:
        renderer.close()
    frames[0].save(out, save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0)
    return len(frames)


def main(argv=None):
    p = runtime.ArgumentParser(prog="python -m gralb_jax.render", description=runtime.summary(__doc__))
    p.add_argument("--env", required=True)
    p.add_argument("--task", required=True, help="test task letter")
    p.add_argument("--checkpoint", default=None, help="trained workdir (default: random actions)")
    # a frame is 0.7 MB in memory until the GIF is written: 5000 of them take 3.5 GB
    p.add_argument("--steps", type=runtime.count(1, 5000), default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="GIF path (default: <checkpoint>/render_<task>.gif, or without a "
                   "checkpoint runs/render/<env>_<task>.gif)")
    args = p.parse_args(argv)
    runtime.setup()
    if args.steps < 1:
        raise GralbError("--steps must be at least 1")
    if args.out:
        out = runtime.check_output_file(args.out, "--out")
    elif args.checkpoint:
        out = os.path.join(experiment.workdir_of(args.checkpoint)[0], f"render_{args.task}.gif")
    else:
        out = os.path.join(runtime.check_output_dir(os.path.join("runs", "render")), f"{args.env}_{args.task}.gif")
    env = envs.make(args.env)
    task = envs.test_task(env, args.task, args.steps)
    qpos = rollout_qpos(env, task, args.steps, jax.random.PRNGKey(args.seed), args.checkpoint)
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    n = render_gif(env, task, qpos, out)
    print(f"wrote {out} ({n} frames)")


if __name__ == "__main__":
    runtime.run_cli(main)
