"""Training: the runtime, the data of a run, the run folder, one runner per stage kind, the trainer.

| Module       | What it holds                                                               |
|--------------|-----------------------------------------------------------------------------|
| `runtime`    | device, torch.distributed, seeds, progress bars                             |
| `data`       | train/test datasets of a config, the epoch order, the one `collate`         |
| `run_folder` | `RunFolder` (config check, metrics.jsonl, checkpoint, weights, results)     |
| `loggers`    | `MetricsLogger`: rows to metrics.jsonl and TensorBoard                      |
| `stages`     | `SupervisedStage`, `ReptileStage`, `FirstOrderMAMLStage`                    |
| `trainer`    | `Trainer` and `build_model`                                                 |

It imports the recipes layer (configs, stages as data) and nothing that evaluates: the trainer
takes its ``evaluate`` function as an argument.
"""

from .data import EpochOrder, collate, create_test_dataset, create_train_dataset, median_depth
from .loggers import MetricsLogger
from .run_folder import RunFolder, load_weights, run_weights
from .runtime import bars_disabled, init_distributed, resolve_device, seed_everything, seed_of, shutdown_distributed
from .stages import STAGE_RUNNERS, FirstOrderMAMLStage, ReptileStage, StageRunner, SupervisedStage, stage_runner
from .trainer import Trainer, build_model

__all__ = ["Trainer", "build_model", "RunFolder", "load_weights", "run_weights", "MetricsLogger", "StageRunner",
           "SupervisedStage", "ReptileStage", "FirstOrderMAMLStage", "STAGE_RUNNERS", "stage_runner",
           "EpochOrder", "collate", "create_train_dataset", "create_test_dataset", "median_depth",
           "resolve_device", "init_distributed", "shutdown_distributed", "seed_everything", "seed_of", "bars_disabled"]
