"""ReptileOptimizer in the Hugging Face ``transformers.Trainer``, with and without ``ReptileCallback``.

Without the callback the Trainer evaluates and checkpoints whatever the model holds: the explored
weights anywhere but right after a meta step, the end of training included. With it, every
evaluation and checkpoint is the meta weights, misaligned ``eval_steps``/``save_steps`` are
refused, gradient accumulation counts optimizer steps, and resumed runs end where uninterrupted
ones do. Everything runs on the CPU with one thread (conftest): the Trainer's run is compared bit
for bit with the plain PyTorch loop over the same batches. Nothing is downloaded.
"""

import ast
import gc
import warnings
from pathlib import Path

import pytest
import safetensors.torch
import torch
import transformers
from torch.optim.lr_scheduler import LambdaLR

from reptile_opt import ReptileOptimizer
from reptile_opt.integrations.transformers import ReptileCallback

pytestmark = pytest.mark.xdist_group("hf_trainer")  # its module fixture is built once: one worker runs it

mse = torch.nn.functional.mse_loss
INNER_STEPS = 3
BATCH = 4


@pytest.fixture(scope="module", autouse=True)
def frozen_heap():
    """Every train() starts with accelerate's free_memory(), a full gc.collect(): with the Trainer's
    modules imported that is ~0.4 s a run on a small machine. Frozen objects stay out of it."""
    transformers.Trainer  # noqa: B018  (the lazy import, done before freezing)
    gc.freeze()
    yield
    gc.unfreeze()


class Regressor(torch.nn.Module):
    """A model as the Trainer wants one: keyword inputs, a dict with the loss out."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.net = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1))

    def forward(self, x, labels=None):
        out = self.net(x)
        return {"loss": mse(out, labels), "logits": out}


def make_data(n, seed):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, 4, generator=g)
    return x, x.sum(1, keepdim=True).sin()


TRAIN = make_data(64, seed=1)
VAL = make_data(16, seed=2)


def as_dataset(data):
    return [{"x": x, "labels": y} for x, y in zip(*data, strict=True)]


def decay(step):
    return 0.9 ** step


def make_optimizer(model):
    return ReptileOptimizer(torch.optim.Adam(model.parameters(), lr=0.02), INNER_STEPS, meta_lr=0.5)


class Spy(transformers.TrainerCallback):
    """What each evaluation saw: the eval loss, the model's parameters and the meta weights."""

    def __init__(self, opt):
        self.opt = opt
        self.evaluations = {}

    def on_evaluate(self, args, state, control, metrics=None, model=None, **kwargs):
        self.evaluations[state.global_step] = (metrics["eval_loss"], clone(model.parameters()),
                                               clone(self.opt.meta_parameters()))


def clone(tensors):
    return [t.detach().clone() for t in tensors]


def same(a, b):
    a, b = list(a), list(b)
    return len(a) == len(b) and all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


def trainer(output_dir, *, callback=True, model=None, spy=True, train=TRAIN, **overrides):
    """A Trainer of ``model`` (a fresh Regressor) under a fresh ReptileOptimizer: (trainer, model, opt, spy)."""
    model = Regressor() if model is None else model
    opt = make_optimizer(model)
    settings = dict(max_steps=8, per_device_train_batch_size=BATCH, per_device_eval_batch_size=16,
                    eval_strategy="steps", eval_steps=3, save_strategy="steps", save_steps=3)
    settings.update(overrides)
    args = transformers.TrainingArguments(
        output_dir=str(output_dir), report_to="none", use_cpu=True, disable_tqdm=True, logging_strategy="no",
        dataloader_num_workers=0, dataloader_pin_memory=False, train_sampling_strategy="sequential",
        max_grad_norm=0.0,  # no clipping: the plain loop below does not clip
        **settings)
    callbacks = ([ReptileCallback()] if callback else []) + ([Spy(opt)] if spy else [])
    result = transformers.Trainer(model=model, args=args, train_dataset=as_dataset(train),
                                  eval_dataset=as_dataset(VAL), optimizers=(opt, LambdaLR(opt, decay)),
                                  callbacks=callbacks)
    return result, model, opt, (callbacks[-1] if spy else None)


def plain_loop(steps, accumulation=1, close=False):
    """The reference: the Trainer's batches in order, ``accumulation`` micro-batches per inner step."""
    model = Regressor()
    opt = make_optimizer(model)
    scheduler = LambdaLR(opt, decay)
    x, y = TRAIN
    batches = iter([(x[i:i + BATCH], y[i:i + BATCH]) for i in range(0, len(x), BATCH)])
    for _ in range(steps):
        for _ in range(accumulation):
            xb, yb = next(batches)
            (mse(model.net(xb), yb) / accumulation).backward()
        opt.step()
        scheduler.step()
        model.zero_grad()
    if close:
        opt.meta_step()
    return model, opt


def perturbed():
    """A model whose weights the checkpoint it resumes from, not its own, must decide the result."""
    model = Regressor()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(1.0)
    return model


def val_loss(weights):
    """The validation loss of these parameter values."""
    model = Regressor()
    with torch.no_grad():
        for p, w in zip(model.parameters(), weights, strict=True):
            p.copy_(w)
        return mse(model.net(VAL[0]), VAL[1]).item()


def checkpoint(folder, model_factory=Regressor, optimizer_factory=make_optimizer):
    """A checkpoint's model.safetensors and the meta weights of the model and optimizer resumed
    from it (between meta-iterations the meta weights are the model's), in parameter order, and
    the optimizer loaded from it (its counters)."""
    model = model_factory()
    saved = safetensors.torch.load_file(folder / "model.safetensors")
    opt = optimizer_factory(model)
    with torch.no_grad():
        for name, param in model.named_parameters():
            param.copy_(saved[name])
    opt.load_state_dict(torch.load(folder / "optimizer.pt", weights_only=True))
    return [saved[name] for name, _ in model.named_parameters()], list(opt.meta_parameters()), opt


# --- (a) what evaluate() and the checkpoints hold -------------------------------------------------

def test_without_the_callback_evaluate_and_checkpoints_see_the_explored_weights(tmp_path):
    # The pitfall, pinned: eval_steps = save_steps = 2 with L = 3, so only step 6 is a boundary;
    # the end of training (step 8) lies inside the third meta-iteration.
    run, model, opt, spy = trainer(tmp_path, callback=False, eval_steps=2, save_steps=2)
    run.train()
    assert sorted(spy.evaluations) == [2, 4, 6, 8]
    for step, (loss, params, meta) in spy.evaluations.items():
        at_boundary = step % INNER_STEPS == 0
        assert same(params, meta) == at_boundary, step
        assert (loss == pytest.approx(val_loss(meta), rel=1e-6)) == at_boundary, step
        saved, saved_meta, _ = checkpoint(tmp_path / f"checkpoint-{step}")
        assert same(saved, saved_meta) == at_boundary, step
    assert not same(model.parameters(), opt.meta_parameters())  # train() left the explored weights
    assert opt.meta_step_count == 2


def test_with_the_callback_evaluate_and_checkpoints_are_the_meta_weights(tmp_path):
    run, model, opt, spy = trainer(tmp_path)  # eval_steps = save_steps = 3 = L, max_steps 8
    run.train()
    assert sorted(spy.evaluations) == [3, 6, 8]
    for step, (loss, params, meta) in spy.evaluations.items():
        assert same(params, meta), step
        assert loss == pytest.approx(val_loss(meta), rel=1e-6)
        saved, saved_meta, _ = checkpoint(tmp_path / f"checkpoint-{step}")
        assert same(saved, meta) and same(saved_meta, meta), step
    # The last meta-iteration (steps 7 and 8 of L = 3) was closed: the plain loop plus a meta_step().
    reference, ref_opt = plain_loop(8, close=True)
    assert same(model.parameters(), reference.parameters())
    assert same(opt.meta_parameters(), ref_opt.meta_parameters())
    assert (opt.inner_step_count, opt.meta_step_count) == (8, 3) == (ref_opt.inner_step_count,
                                                                      ref_opt.meta_step_count)
    # After train(), evaluate() and save_model() see the meta weights too.
    assert run.evaluate()["eval_loss"] == pytest.approx(val_loss(opt.meta_parameters()), rel=1e-6)
    run.save_model(str(tmp_path / "final"))
    final = safetensors.torch.load_file(tmp_path / "final" / "model.safetensors")
    assert same([final[n] for n, _ in model.named_parameters()], opt.meta_parameters())


def test_a_pretrained_model_saves_its_meta_weights(tmp_path):
    # A transformers model from a config (nothing downloaded): the checkpoint goes through
    # save_pretrained, and from_pretrained loads the meta weights back.
    config = transformers.BertConfig(vocab_size=32, hidden_size=16, num_hidden_layers=2, num_attention_heads=2,
                                     intermediate_size=32, max_position_embeddings=16, num_labels=2)

    def bert():
        torch.manual_seed(0)
        return transformers.BertForSequenceClassification(config)

    def adamw(model):
        return ReptileOptimizer(torch.optim.AdamW(model.parameters(), lr=1e-3), INNER_STEPS, meta_lr=0.5)

    model = bert()
    opt = adamw(model)
    g = torch.Generator().manual_seed(3)
    data = [{"input_ids": torch.randint(0, 32, (8,), generator=g), "labels": torch.tensor(i % 2)}
            for i in range(32)]
    args = transformers.TrainingArguments(
        output_dir=str(tmp_path), report_to="none", use_cpu=True, disable_tqdm=True, logging_strategy="no",
        dataloader_pin_memory=False, max_steps=5, per_device_train_batch_size=4, save_strategy="steps",
        save_steps=3, eval_strategy="no")
    transformers.Trainer(model=model, args=args, train_dataset=data, optimizers=(opt, LambdaLR(opt, decay)),
                         callbacks=[ReptileCallback()]).train()
    for step in (3, 5):  # a boundary, and the end of training inside the second meta-iteration
        saved, saved_meta, _ = checkpoint(tmp_path / f"checkpoint-{step}", bert, adamw)
        assert same(saved, saved_meta), step
    assert same(saved_meta, opt.meta_parameters())
    loaded = transformers.BertForSequenceClassification.from_pretrained(tmp_path / "checkpoint-5")
    assert same(loaded.parameters(), opt.meta_parameters())
    assert opt.meta_step_count == 2


def test_a_run_stopped_inside_a_meta_iteration_ends_on_the_meta_weights(tmp_path):
    class StopAtStep4(transformers.TrainerCallback):  # after ReptileCallback: closed in on_train_end
        def on_step_end(self, args, state, control, **kwargs):
            control.should_training_stop = state.global_step == 4

    run, model, opt, _ = trainer(tmp_path, spy=False, eval_strategy="no", save_strategy="no")
    run.add_callback(StopAtStep4())
    run.train()
    assert (opt.inner_step_count, opt.meta_step_count) == (4, 2)
    assert same(model.parameters(), opt.meta_parameters())
    reference, _ = plain_loop(4, close=True)
    assert same(model.parameters(), reference.parameters())


# --- (b) alignment with L ---------------------------------------------------------------------------

@pytest.mark.parametrize("overrides, argument", [
    (dict(eval_steps=2), "eval_steps"),
    (dict(eval_steps=0.25), "eval_steps"),  # a fraction of max_steps 8: every 2 steps
    (dict(save_steps=4), "save_steps"),
    (dict(eval_strategy="no", eval_steps=2, save_steps=5), "save_steps"),
])
def test_misaligned_eval_or_save_steps_are_refused_before_the_first_step(tmp_path, overrides, argument):
    run, model, opt, _ = trainer(tmp_path, **overrides)
    with pytest.raises(ValueError, match=rf"^Invalid {argument}: .* not a multiple of .*inner_steps=3"):
        run.train()
    assert opt.inner_step_count == 0


def test_steps_the_strategy_does_not_use_are_not_checked(tmp_path):
    run, _, opt, _ = trainer(tmp_path, eval_strategy="no", eval_steps=2, save_strategy="no", save_steps=4,
                             spy=False)
    run.train()
    assert opt.meta_step_count == 3  # two whole meta-iterations and the closed last one


def test_the_callback_needs_a_reptile_optimizer(tmp_path):
    args = transformers.TrainingArguments(output_dir=str(tmp_path), report_to="none", use_cpu=True, max_steps=2,
                                          disable_tqdm=True, per_device_train_batch_size=BATCH)
    run = transformers.Trainer(model=Regressor(), args=args, train_dataset=as_dataset(TRAIN),
                               callbacks=[ReptileCallback()])  # the Trainer's own AdamW
    with pytest.raises(TypeError, match="not a ReptileOptimizer"):
        run.train()


def test_epoch_ends_inside_a_meta_iteration_close_it_with_one_warning(tmp_path):
    # 20 examples in batches of 4: epochs of 5 optimizer steps, L = 3. The epoch-end evaluation at
    # step 5 cuts the second meta-iteration short (warned); step 10 ends training (silently).
    run, model, opt, spy = trainer(tmp_path, train=make_data(20, seed=1), max_steps=-1, num_train_epochs=2,
                                   eval_strategy="epoch", save_strategy="no")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        run.train()
    ours = [w for w in caught if "ReptileCallback" in str(w.message)]
    assert len(ours) == 1 and "end of epoch 1 (step 5)" in str(ours[0].message)
    assert sorted(spy.evaluations) == [5, 10]
    assert all(same(params, meta) for _, params, meta in spy.evaluations.values())
    assert (opt.inner_step_count, opt.meta_step_count) == (10, 4)  # steps 1-3, 4-5, 6-8, 9-10
    assert same(model.parameters(), opt.meta_parameters())


# --- (c) resuming -------------------------------------------------------------------------------------

def test_resume_from_a_mid_iteration_checkpoint(tmp_path):
    # A run without the callback checkpoints at step 4, one inner step into the second meta-iteration:
    # model.safetensors holds the explored weights, optimizer.pt the meta weights and the position.
    first, model, opt, _ = trainer(tmp_path / "first", callback=False, spy=False, max_steps=9, save_steps=4,
                                   eval_strategy="no")
    first.train()
    folder = tmp_path / "first" / "checkpoint-4"
    saved, saved_meta, saved_opt = checkpoint(folder)
    assert (saved_opt.inner_step_count, saved_opt.meta_step_count) == (4, 1) and not same(saved, saved_meta)
    reference, ref_opt = plain_loop(9)
    assert same(model.parameters(), reference.parameters())

    # Resumed as it was made: ends on the uninterrupted run's weights.
    resumed, resumed_model, resumed_opt, _ = trainer(tmp_path / "again", callback=False, spy=False, model=perturbed(),
                                                     max_steps=9, save_steps=4, eval_strategy="no")
    resumed.train(resume_from_checkpoint=str(folder))
    assert same(resumed_model.parameters(), model.parameters())
    assert same(resumed_opt.meta_parameters(), opt.meta_parameters())
    assert (resumed_opt.inner_step_count, resumed_opt.meta_step_count) == (9, 3)

    # Resumed with the callback. The Trainer takes eval_steps and save_steps from the checkpoint's
    # trainer_state.json, not from the arguments: its save_steps 4 is refused.
    refused, *_ = trainer(tmp_path / "refused", model=perturbed(), max_steps=8, save_steps=3)
    with pytest.raises(ValueError, match=r"^Invalid save_steps: 4 \(from the checkpoint's trainer_state.json"):
        refused.train(resume_from_checkpoint=str(folder))
    # Without saves: the meta-iterations stay where they were (3, 6, then 7-8 closed), and the
    # evaluations (the checkpoint's eval_steps 3) see the meta weights.
    resumed, resumed_model, resumed_opt, spy = trainer(tmp_path / "callback", model=perturbed(), max_steps=8,
                                                       save_strategy="no")
    resumed.train(resume_from_checkpoint=str(folder))
    assert sorted(spy.evaluations) == [6, 8]
    assert all(same(params, meta) for _, params, meta in spy.evaluations.values())
    reference, ref_opt = plain_loop(8, close=True)
    assert same(resumed_model.parameters(), reference.parameters())
    assert (resumed_opt.inner_step_count, resumed_opt.meta_step_count) == (8, 3)


def test_resume_with_the_callback_ends_where_the_uninterrupted_run_does(tmp_path):
    uninterrupted, model, opt, _ = trainer(tmp_path / "first", spy=False)  # checkpoints at 3, 6 and 8
    uninterrupted.train()
    resumed, resumed_model, resumed_opt, spy = trainer(tmp_path / "again", model=perturbed())
    resumed.train(resume_from_checkpoint=str(tmp_path / "first" / "checkpoint-3"))
    assert same(resumed_model.parameters(), model.parameters())
    assert same(resumed_opt.meta_parameters(), opt.meta_parameters())
    assert (resumed_opt.inner_step_count, resumed_opt.meta_step_count) == (8, 3)
    assert sorted(spy.evaluations) == [6, 8]


# --- (d) gradient accumulation ------------------------------------------------------------------------

def test_gradient_accumulation_counts_optimizer_steps(tmp_path):
    # gradient_accumulation_steps = 2: one inner step per 2 micro-batches, so a meta-iteration of
    # L = 3 inner steps is 6 micro-batches, and eval_steps = 3 (not 6) is the boundary.
    run, model, opt, spy = trainer(tmp_path, gradient_accumulation_steps=2, max_steps=6, save_strategy="no")
    run.train()
    assert run.state.global_step == opt.inner_step_count == 6 and opt.meta_step_count == 2
    assert sorted(spy.evaluations) == [3, 6]
    assert all(same(params, meta) for _, params, meta in spy.evaluations.values())
    reference, ref_opt = plain_loop(6, accumulation=2)
    assert same(model.parameters(), reference.parameters())
    assert same(opt.meta_parameters(), ref_opt.meta_parameters())


def test_import_reptile_opt_stays_free_of_transformers():
    """Only reptile_opt/integrations/transformers.py imports transformers."""
    package = Path(__file__).resolve().parents[1] / "reptile_opt"
    for path in sorted(package.rglob("*.py")):
        if path == package / "integrations" / "transformers.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            modules = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else []
            assert not any(m.split(".")[0] == "transformers" for m in modules), path
