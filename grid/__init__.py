"""Core physics of the distribution state estimator: feeder model, measurements, estimators."""

from grid.errors import (
    ConvergenceError,
    DsseError,
    FeederError,
    InvalidMeasurement,
    InvalidScenario,
    NotObservableError,
)

__all__ = [
    "ConvergenceError",
    "DsseError",
    "FeederError",
    "InvalidMeasurement",
    "InvalidScenario",
    "NotObservableError",
]
