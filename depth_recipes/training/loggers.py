"""Where a run's rows go: buffered, then appended to metrics.jsonl at every checkpoint, and to
TensorBoard (if installed) as they come. Only rank 0 writes."""

from __future__ import annotations

import logging

from .run_folder import RunFolder

__all__ = ["MetricsLogger"]

logger = logging.getLogger(__name__)


class MetricsLogger:
    """Collects a run's metric rows: `log` keeps a row (and writes its loss to TensorBoard when installed),
    `flush` appends the pending rows to the run's metrics.jsonl on rank 0, `close` closes TensorBoard.
    """
    def __init__(self, run: RunFolder, *, rank: int = 0) -> None:
        self.run, self.rank = run, rank
        self._pending: list[dict] = []
        self._tensorboard = None
        if rank == 0:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # TensorBoard is optional
                logger.debug("tensorboard is not installed: metrics.jsonl only")
            else:
                self._tensorboard = SummaryWriter(str(run.path / "tensorboard"))

    def log(self, row: dict) -> None:
        self._pending.append(row)
        if self._tensorboard is not None and "loss" in row:
            self._tensorboard.add_scalar(f"{row['stage']}/loss", row["loss"], row["step"])

    def flush(self) -> int:
        """Append the pending rows (rank 0 only); the rows in the file (0 on other ranks)."""
        rows, self._pending = self._pending, []
        return self.run.append_metrics(rows) if self.rank == 0 else 0

    def close(self) -> None:
        if self._tensorboard is not None:
            self._tensorboard.close()
