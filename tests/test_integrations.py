"""ReptileOptimizer inside other people's training loops, each checked against the plain PyTorch loop.

Lightning (automatic and manual optimization, checkpoints and ``ckpt_path`` resume), Accelerate
(``prepare``, ``save_state``/``load_state``), ``ZeroRedundancyOptimizer`` as the inner optimizer,
and EMA/SWA of the meta weights with ``torch.optim.swa_utils.AveragedModel``. Everything runs on
the CPU with one thread (conftest), where the frameworks run the same kernels in the same order
as the plain loop: the weights are compared bit for bit.
"""

import itertools
import warnings

import accelerate
import lightning.pytorch as pl
import pytest
import torch
from torch.optim.lr_scheduler import LambdaLR
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn, update_bn
from torch.utils.data import DataLoader, TensorDataset

from reptile_opt import FineGrainedTasks, ReptileOptimizer

mse = torch.nn.functional.mse_loss
INNER_STEPS = 3


def decay(step):
    return 0.9 ** step


def make_model(seed=0):
    torch.manual_seed(seed)
    return torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1))


def make_loader(n=32, batch_size=8):
    g = torch.Generator().manual_seed(1)
    x = torch.randn(n, 4, generator=g)
    return DataLoader(TensorDataset(x, x.sum(1, keepdim=True).sin()), batch_size=batch_size)


def make_optimizer(params, inner_steps=INNER_STEPS):
    return ReptileOptimizer(torch.optim.Adam(params, lr=0.02), inner_steps=inner_steps, meta_lr=0.5)


def plain_loop(epochs, mode="same", inner_steps=INNER_STEPS):
    """The reference: the README's loop, with a per-step scheduler on α."""
    model = make_model()
    opt = make_optimizer(model.parameters(), inner_steps)
    scheduler = LambdaLR(opt, decay)
    tasks = FineGrainedTasks(make_loader(), inner_steps, mode=mode, drop_last=False)
    for _ in range(epochs):
        for x, y in tasks:
            opt.zero_grad()
            mse(model(x), y).backward()
            opt.step()
            scheduler.step()
    return model, opt


def assert_same_weights(model, reference, opt=None, ref_opt=None):
    for a, b in zip(model.state_dict().values(), reference.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    if opt is not None:
        assert all(torch.equal(a, b) for a, b in zip(opt.meta_parameters(), ref_opt.meta_parameters(), strict=True))
        assert (opt.inner_step_count, opt.meta_step_count) == (ref_opt.inner_step_count, ref_opt.meta_step_count)


# --- Lightning ----------------------------------------------------------------------------------

class AutomaticModule(pl.LightningModule):
    def __init__(self, mode="same"):
        super().__init__()
        self.net = make_model()
        self.mode = mode

    def training_step(self, batch, batch_idx):
        x, y = batch
        return mse(self.net(x), y)

    def configure_optimizers(self):
        opt = make_optimizer(self.net.parameters())
        return {"optimizer": opt, "lr_scheduler": {"scheduler": LambdaLR(opt, decay), "interval": "step"}}

    def train_dataloader(self):
        return FineGrainedTasks(make_loader(), INNER_STEPS, mode=self.mode, drop_last=False)


class ManualModule(AutomaticModule):
    def __init__(self):
        super().__init__()
        self.automatic_optimization = False

    def training_step(self, batch, batch_idx):
        opt, scheduler = self.optimizers(), self.lr_schedulers()
        x, y = batch
        opt.zero_grad()
        self.manual_backward(mse(self.net(x), y))
        opt.step()
        scheduler.step()


def trainer(tmp_path, **kwargs):
    return pl.Trainer(accelerator="cpu", devices=1, logger=False, enable_progress_bar=False,
                      enable_model_summary=False, default_root_dir=tmp_path, **kwargs)


@pytest.fixture
def quiet_lightning():
    with warnings.catch_warnings():  # the data loader's workers, the missing validation loop, ...
        warnings.simplefilter("ignore")
        yield


def reptile_of(module):
    return module.trainer.strategy.optimizers[0]


@pytest.mark.usefixtures("quiet_lightning")
def test_lightning_automatic_optimization_matches_the_plain_loop(tmp_path):
    module = AutomaticModule()
    trainer(tmp_path, max_epochs=2, enable_checkpointing=False).fit(module)
    model, opt = plain_loop(epochs=2)
    assert_same_weights(module.net, model, reptile_of(module), opt)
    assert opt.meta_step_count == 2 * 4  # two epochs of 4 batches, a meta step per batch


@pytest.mark.usefixtures("quiet_lightning")
def test_lightning_manual_optimization_matches_the_plain_loop(tmp_path):
    module = ManualModule()
    trainer(tmp_path, max_epochs=2, enable_checkpointing=False).fit(module)
    model, opt = plain_loop(epochs=2)
    assert_same_weights(module.net, model, reptile_of(module), opt)


@pytest.mark.usefixtures("quiet_lightning")
def test_lightning_resume_from_a_mid_iteration_checkpoint(tmp_path):
    # "fresh" mode, 4 batches an epoch, L = 3: every epoch ends inside a meta-iteration, so the
    # epoch-end checkpoint holds the explored weights, the meta weights and the step counter.
    checkpoint = pl.callbacks.ModelCheckpoint(dirpath=tmp_path / "ckpt", save_top_k=-1, every_n_epochs=1)
    interrupted = AutomaticModule(mode="fresh")
    trainer(tmp_path, max_epochs=1, callbacks=[checkpoint]).fit(interrupted)
    [path] = sorted((tmp_path / "ckpt").glob("*.ckpt"))
    saved = torch.load(path, weights_only=True)["optimizer_states"][0]
    assert saved["param_groups"][0]["reptile"]["steps_in_iteration"] == 1  # the wrapper's entries

    resumed = AutomaticModule(mode="fresh")
    with torch.no_grad():  # the checkpoint, not these weights, must decide the result
        for p in resumed.parameters():
            p.add_(1.0)
    trainer(tmp_path, max_epochs=3, enable_checkpointing=False).fit(resumed, ckpt_path=path)
    model, opt = plain_loop(epochs=3, mode="fresh")
    assert_same_weights(resumed.net, model, reptile_of(resumed), opt)
    assert opt.meta_step_count == 4 and opt.inner_step_count == 12


# --- Accelerate ---------------------------------------------------------------------------------

def accelerated(steps, start=0, load_from=None, save_to=None, save_at=None):
    """The plain loop through Accelerator.prepare; optionally resumed from / saved to a folder."""
    accelerator = accelerate.Accelerator(cpu=True)
    model = make_model()
    opt = make_optimizer(model.parameters())
    scheduler = LambdaLR(opt, decay)
    model, opt, loader, scheduler = accelerator.prepare(model, opt, make_loader(), scheduler)
    if load_from is not None:
        accelerator.load_state(load_from)
    tasks = itertools.chain.from_iterable(itertools.repeat(FineGrainedTasks(loader, INNER_STEPS)))
    for step, (x, y) in enumerate(itertools.islice(tasks, start, steps), start):
        if step == save_at:
            accelerator.save_state(save_to)
        opt.zero_grad()
        accelerator.backward(mse(model(x), y))
        opt.step()
        scheduler.step()
    return accelerator.unwrap_model(model), opt.optimizer


def test_accelerate_matches_the_plain_loop_and_resumes_from_save_state(tmp_path):
    steps = 2 * 4 * INNER_STEPS  # two epochs
    model, opt = accelerated(steps, save_to=tmp_path / "state", save_at=13)  # mid-iteration
    reference, ref_opt = plain_loop(epochs=2)
    assert_same_weights(model, reference, opt, ref_opt)
    resumed, resumed_opt = accelerated(steps, start=13, load_from=tmp_path / "state")
    assert_same_weights(resumed, reference, resumed_opt, ref_opt)


# --- ZeroRedundancyOptimizer --------------------------------------------------------------------


@pytest.fixture
def process_group(tmp_path):
    import torch.distributed as dist

    if dist.is_initialized():
        pytest.fail("a process group is already initialized in this process")
    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'store'}", rank=0, world_size=1)
    yield
    dist.destroy_process_group()


@pytest.mark.usefixtures("process_group")
@pytest.mark.parametrize("bucket_view", [False, True], ids=["params", "bucket_view"])
def test_zero_redundancy_optimizer_as_the_inner_optimizer(bucket_view):
    from torch.distributed.optim import ZeroRedundancyOptimizer

    def run(inner_factory, steps, state=None):
        model = make_model()
        opt = ReptileOptimizer(inner_factory(model.parameters()), INNER_STEPS, meta_lr=0.5)
        if state is not None:
            model.load_state_dict(state["model"])
            opt.load_state_dict(state["opt"])
        for x, y in itertools.islice(FineGrainedTasks(make_loader(), INNER_STEPS), *steps):
            opt.zero_grad()
            mse(model(x), y).backward()
            opt.step()
        return model, opt

    def zero(params):
        return ZeroRedundancyOptimizer(params, optimizer_class=torch.optim.Adam, lr=0.02,
                                       parameters_as_bucket_view=bucket_view)

    reference, ref_opt = run(lambda params: torch.optim.Adam(params, lr=0.02), (0, 12))
    model, opt = run(zero, (0, 7))
    opt.inner.consolidate_state_dict(to=0)  # ZeRO's state_dict() needs this first, on every rank
    state = {"model": model.state_dict(), "opt": opt.state_dict()}
    model, opt = run(zero, (7, 12), state)
    assert_same_weights(model, reference, opt, ref_opt)


# --- EMA / SWA of the meta weights --------------------------------------------------------------


def test_ema_and_swa_of_the_meta_weights_through_the_post_hook():
    model = torch.nn.Sequential(make_model(), torch.nn.BatchNorm1d(1))
    opt = make_optimizer(model.parameters())
    # After a meta step the model is on the new meta weights: average the model itself.
    ema = AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(0.9), use_buffers=False)
    swa = AveragedModel(model)
    history = []

    def average(o):
        ema.update_parameters(model)
        swa.update_parameters(model)
        history.append([s.clone() for s in o.meta_parameters()])

    opt.register_meta_step_post_hook(average)
    loader = make_loader()
    for x, y in FineGrainedTasks(loader, INNER_STEPS):
        opt.zero_grad()
        mse(model(x), y).backward()
        opt.step()
    update_bn(((x,) for x, _ in loader), swa)  # the SWA model's own BatchNorm statistics

    assert len(history) == opt.meta_step_count == 4 == swa.n_averaged.item() == ema.n_averaged.item()
    expected_ema = history[0]
    for weights in history[1:]:
        expected_ema = [0.9 * e + 0.1 * w for e, w in zip(expected_ema, weights, strict=True)]
    expected_swa = [torch.stack(ws).mean(0) for ws in zip(*history, strict=True)]
    for averaged, expected in ((ema, expected_ema), (swa, expected_swa)):
        assert all(torch.allclose(a, e, rtol=0, atol=1e-6)
                   for a, e in zip(averaged.module.parameters(), expected, strict=True))
    assert not torch.equal(swa.module[1].running_mean, model[1].running_mean)
