"""Own models (``model.factory``) under a hostile user: a model that cannot train is refused in
one line naming the factory, not a traceback from the optimizer or the loss."""

from __future__ import annotations

import json

import pytest

from depth_recipes.cli import main

from .tiny import TINY

MODELS = '''
from torch import nn


class NoParameters(nn.Module):
    def forward(self, x):
        return x[:, :1] * 0 + 2.0


class Detached(nn.Module):
    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(3, 1, 3, padding=1)

    def forward(self, x):
        return nn.functional.softplus(self.conv(x)).detach() + 0.1


class HalfSizeInTraining(nn.Module):
    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(3, 1, 3, padding=1)

    def forward(self, x):
        y = nn.functional.softplus(self.conv(x)) + 0.1
        return y[..., ::2, ::2] if self.training else y


def no_parameters():
    return NoParameters()


def detached():
    return Detached()


def half_size_in_training():
    return HalfSizeInTraining()
'''


@pytest.mark.parametrize("factory, message", [
    ("no_parameters", "models.py:no_parameters: its model has no trainable parameters (nothing to train)"),
    ("detached", "models.py:detached: its output carries no gradient to its parameters"),
    ("half_size_in_training", "models.py:half_size_in_training in train mode gives depth of another shape than in "
                              "eval mode ((4, 1, 16, 16) != (4, 1, 32, 32))"),
])
def test_a_model_that_cannot_train_is_one_line_naming_the_factory(tmp_path, capsys, factory, message):
    (tmp_path / "models.py").write_text(MODELS)
    overrides = {**TINY, "data.train_limit": 8, "data.test_limit": 2,
                 "model.factory": f"{tmp_path / 'models.py'}:{factory}"}
    args = [f"{k}={json.dumps(v)}" for k, v in overrides.items()]
    assert main(["run", "supervised", "--out", str(tmp_path / "run"), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
