"""Moved to `gralb_jax.robot.path_following` (`evaluate` as `run_conditions`). This old path re-exports them
with a DeprecationWarning."""

from gralb_jax._moved import reexport

reexport(__name__, globals(), {
    "TEST_CONDITIONS": "gralb_jax.robot.path_following",
    "evaluate": "gralb_jax.robot.path_following:run_conditions",
    "follow": "gralb_jax.robot.path_following",
    "markdown": "gralb_jax.robot.path_following",
    "plot_costs": "gralb_jax.robot.path_following",
    "plot_xy": "gralb_jax.robot.path_following",
})
