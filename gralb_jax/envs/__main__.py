"""`python -m gralb_jax.envs`: print the registry (sizes and named test tasks of each env)."""

from gralb_jax.envs.base import Env
from gralb_jax.envs.registry import REGISTRY, make
from gralb_jax.runtime import setup


def main(episode_length: int = 1000) -> None:
    setup()
    for name, (_, desc) in REGISTRY.items():
        env = make(name)
        print(f"{name}: {desc}")
        print(f"  observation_size={env.observation_size} action_size={env.action_size} dt={env.dt}")
        if not isinstance(env, Env):
            print("  trained from recorded runs; evaluated on its (simulated) robot: python -m gralb_jax.robot evaluate")
            continue
        for letter, (tdesc, _) in env.test_tasks(episode_length).items():
            print(f"  ({letter}) {tdesc}  [T={episode_length}]")


if __name__ == "__main__":
    main()
