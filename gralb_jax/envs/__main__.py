"""`python -m gralb_jax.envs`: print the registry (sizes and named test tasks of each env)."""

from gralb_jax.envs.registry import REGISTRY, make


def main(episode_length: int = 1000) -> None:
    from gralb_jax.runtime import quiet

    quiet()
    for name, (_, desc) in REGISTRY.items():
        env = make(name)
        print(f"{name}: {desc}")
        print(f"  observation_size={env.observation_size} action_size={env.action_size} dt={env.dt}")
        for letter, (tdesc, _) in env.test_tasks(episode_length).items():
            print(f"  ({letter}) {tdesc}  [T={episode_length}]")


if __name__ == "__main__":
    main()
