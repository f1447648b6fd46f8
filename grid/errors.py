"""The project's exception family.

::

    DsseError
    ├── FeederError            a feeder file or model folder is unusable
    │   ├── FeederCompileError an OpenDSS source does not compile or solve
    │   └── PartitionError     P2N2's PMU partitions cannot be built on the bus graph
    ├── InvalidScenario        a scenario file is malformed
    ├── InvalidMeasurement     a snapshot holds measurements that cannot be used
    ├── NotObservableError     the measurements do not determine every node
    ├── ConvergenceError       an iterative estimator did not converge
    └── ModelError             a trained model and its manifest are inconsistent
"""

from __future__ import annotations

from collections.abc import Sequence


class DsseError(Exception):
    """Base of every error the project raises on purpose."""


class FeederError(DsseError):
    """A feeder file or model folder is unusable."""


class FeederCompileError(FeederError):
    """An OpenDSS source does not compile or solve."""


class PartitionError(FeederError):
    """P2N2's PMU partitions cannot be built on the feeder's bus graph."""


class InvalidScenario(DsseError):
    """A scenario file is malformed."""


class ModelError(DsseError):
    """A trained model and its manifest are inconsistent."""


class InvalidMeasurement(DsseError):
    """A snapshot holds measurements that cannot be used.

    Attributes:
        problems: one human-readable line per problem found; validation gathers all of
            them before raising.
    """

    def __init__(self, problems: Sequence[str]) -> None:
        self.problems = list(problems)
        head = self.problems[0] if self.problems else "invalid measurement"
        more = f" (and {len(self.problems) - 1} more)" if len(self.problems) > 1 else ""
        super().__init__(head + more)


class NotObservableError(DsseError):
    """The measurements do not determine every node's voltage.

    Attributes:
        nodes: the ``bus.phase`` nodes that cannot be estimated.
    """

    def __init__(self, nodes: Sequence[str], message: str | None = None) -> None:
        self.nodes = list(nodes)
        shown = ", ".join(self.nodes[:12]) + (" …" if len(self.nodes) > 12 else "")
        super().__init__(
            message or f"snapshot is not observable: {len(self.nodes)} node(s) cannot be "
            f"estimated: {shown}"
        )


class ConvergenceError(DsseError):
    """An iterative estimator did not converge within its iteration limit."""
