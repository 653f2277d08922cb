"""Data: the dataset format, sources (simulator, Stanford logs, toy) and the pipeline."""

from helijax.data.dataset import DatasetError, Parts, load_dataset, save_dataset  # noqa: F401
