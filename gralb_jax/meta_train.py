"""Moved to `gralb_jax.algorithms.model_based.meta_train` (Trainer, OfflineTrainer and TrainerConfig as MetaTrainer,
OfflineMetaTrainer and MetaTrainerConfig) and `gralb_jax.algorithms.base` (SeedBatch). This old path re-exports them with a
DeprecationWarning."""

from gralb_jax._moved import reexport

reexport(__name__, globals(), {
    "DIAGNOSTIC_WINDOWS": "gralb_jax.algorithms.model_based.meta_train",
    "MetaTrainer": "gralb_jax.algorithms.model_based.meta_train",
    "MetaTrainerConfig": "gralb_jax.algorithms.model_based.meta_train",
    "OfflineMetaTrainer": "gralb_jax.algorithms.model_based.meta_train",
    "OfflineTrainer": "gralb_jax.algorithms.model_based.meta_train:OfflineMetaTrainer",
    "SeedBatch": "gralb_jax.algorithms.base",
    "TrainState": "gralb_jax.algorithms.model_based.meta_train",
    "Trainer": "gralb_jax.algorithms.model_based.meta_train:MetaTrainer",
    "TrainerConfig": "gralb_jax.algorithms.model_based.meta_train:MetaTrainerConfig",
    "make_optimizer": "gralb_jax.algorithms.model_based.meta_train",
})
