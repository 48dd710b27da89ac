"""Errors of the data layer. Each message says what was wrong, where, and what to do."""

from __future__ import annotations


class DataError(ValueError):
    """Base class: bad or missing input data."""


class DatasetNotFoundError(DataError):
    """The dataroot, the version folder or one of its tables is missing."""


class TableError(DataError):
    """A nuScenes table (or map/CAN-bus file) exists but cannot be read or is inconsistent."""


class SceneDataError(DataError):
    """One scene cannot be turned into a :class:`~vlmmpc.types.Scene` (NaN poses, no frames…)."""
