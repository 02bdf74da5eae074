"""FineGrainedTasks: how batches are served to the inner steps."""

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from torch.utils.data import DataLoader, DistributedSampler, TensorDataset

from reptile_opt import FineGrainedTasks, ReptileOptimizer


@given(n=st.integers(0, 7), steps=st.integers(1, 4))
def test_same_mode_serves_each_batch_inner_steps_times(n, steps):
    tasks = FineGrainedTasks(range(n), steps)
    assert list(tasks) == [b for b in range(n) for _ in range(steps)]
    assert len(tasks) == n * steps and tasks.meta_iterations == n


@given(n=st.integers(0, 11), steps=st.integers(1, 4), drop_last=st.booleans())
def test_fresh_mode_serves_a_new_batch_per_step(n, steps, drop_last):
    tasks = FineGrainedTasks(range(n), steps, mode="fresh", drop_last=drop_last)
    served = list(tasks)
    whole = n - n % steps
    assert served == list(range(whole if drop_last else n))
    assert len(tasks) == len(served)
    assert tasks.meta_iterations == n // steps


def test_augment_is_applied_anew_at_every_inner_step():
    calls = []

    def augment(batch):
        calls.append(batch)
        return batch + len(calls) * 100

    served = list(FineGrainedTasks([1, 2], 3, augment=augment))
    assert calls == [1, 1, 1, 2, 2, 2]
    assert served == [101, 201, 301, 402, 502, 602]


def test_a_dataloader_with_a_distributed_sampler():
    data = TensorDataset(torch.arange(10.0))
    sampler = DistributedSampler(data, num_replicas=2, rank=1, shuffle=True, seed=0)
    loader = DataLoader(data, batch_size=2, sampler=sampler)
    tasks = FineGrainedTasks(loader, 2, mode="fresh")
    tasks.set_epoch(3)
    assert sampler.epoch == 3
    epoch3 = [b[0].tolist() for b in tasks]
    assert len(epoch3) == len(tasks) == 2  # 5 samples on this rank -> 3 batches -> 2 whole steps
    tasks.set_epoch(4)
    assert [b[0].tolist() for b in tasks] != epoch3


def test_sources_without_len_still_iterate():
    tasks = FineGrainedTasks((i for i in range(3)), 2)
    with pytest.raises(TypeError):
        len(tasks)
    assert list(tasks) == [0, 0, 1, 1, 2, 2]


@pytest.mark.parametrize(
    "kwargs, error, message",
    [
        (dict(inner_steps=0), ValueError, "Invalid inner_steps: 0"),
        (dict(inner_steps=1.5), TypeError, "Invalid inner_steps: 1.5"),
        (dict(inner_steps=2, mode="new"), ValueError, "Invalid mode: 'new'"),
        (dict(inner_steps=2, augment=5), TypeError, "Invalid augment"),
        (dict(inner_steps=2, drop_last="no"), TypeError, "Invalid drop_last: 'no'"),
        (dict(inner_steps=2, drop_last=0), TypeError, "Invalid drop_last: 0"),
        (dict(inner_steps=torch.optim.SGD([torch.zeros(1, requires_grad=True)], lr=0.1)), TypeError,
         "Invalid inner_steps"),
        (dict(inner_steps=2, optimizer=3), TypeError, "Invalid optimizer: expected a ReptileOptimizer"),
    ],
)
def test_invalid_arguments(kwargs, error, message):
    with pytest.raises(error, match=message):
        FineGrainedTasks([1], **kwargs)


class Recording:
    """A source that logs every batch pulled from it; ``sized`` gives it a len()."""

    def __init__(self, n, log, sized=True):
        self.n, self.log, self.sized = n, log, sized

    def __iter__(self):
        for i in range(self.n):
            self.log.append(("pull", i))
            yield i

    def __len__(self):
        if not self.sized:
            raise TypeError("no len")
        return self.n


def served(tasks, log):
    for batch in tasks:
        log.append(("serve", batch))
    return log


@pytest.mark.parametrize("drop_last", [True, False])
def test_fresh_mode_pulls_one_batch_per_inner_step(drop_last):
    log = []
    served(FineGrainedTasks(Recording(7, log), 3, mode="fresh", drop_last=drop_last), log)
    kept = 6 if drop_last else 7
    assert log == [e for i in range(kept) for e in (("pull", i), ("serve", i))]  # batch 6 not pulled


def test_fresh_mode_reads_a_source_without_len_one_meta_iteration_ahead_to_drop_the_last():
    log = []
    served(FineGrainedTasks(Recording(7, log, sized=False), 3, mode="fresh"), log)
    group = lambda g: [("pull", i) for i in g] + [("serve", i) for i in g]  # noqa: E731
    assert log == group([0, 1, 2]) + group([3, 4, 5]) + [("pull", 6)]
    log = []
    served(FineGrainedTasks(Recording(4, log, sized=False), 3, mode="fresh", drop_last=False), log)
    assert log == [e for i in range(4) for e in (("pull", i), ("serve", i))]


def reptile(inner_steps):
    return ReptileOptimizer(torch.optim.SGD([torch.nn.Parameter(torch.zeros(2))], lr=0.1), inner_steps)


def test_the_optimizer_gives_inner_steps_and_keeps_giving_it_after_a_load():
    opt = reptile(3)
    tasks = FineGrainedTasks([10, 20], opt)
    assert tasks.inner_steps == 3 and list(tasks) == [10, 10, 10, 20, 20, 20]
    opt.inner_steps = 2  # read at the start of each pass
    assert list(tasks) == [10, 10, 20, 20]
    fresh = FineGrainedTasks([1, 2, 3, 4, 5], reptile(2), "fresh")  # positional mode still works
    assert list(fresh) == [1, 2, 3, 4]


def test_an_explicit_inner_steps_that_disagrees_with_the_optimizer_is_refused():
    opt = reptile(4)
    with pytest.raises(ValueError, match="Invalid inner_steps: 3, but the ReptileOptimizer takes its meta step "
                                         "every 4 inner steps"):
        FineGrainedTasks([1], 3, optimizer=opt)
    tasks = FineGrainedTasks([1], 4, optimizer=opt)
    assert list(tasks) == [1] * 4
    opt.inner_steps = 2
    with pytest.raises(ValueError, match="Invalid inner_steps: 4"):
        list(tasks)  # checked again at the start of each pass
    with pytest.raises(ValueError, match="another ReptileOptimizer"):
        FineGrainedTasks([1], reptile(2), optimizer=opt)


def test_the_contract_forms_still_work():
    assert list(FineGrainedTasks([7], 2)) == [7, 7]
    assert list(FineGrainedTasks([7], inner_steps=2, mode="same", augment=None)) == [7, 7]


@pytest.mark.parametrize("mode", ["same", "fresh"])
def test_a_used_up_generator_is_an_error_not_an_empty_epoch(mode):
    tasks = FineGrainedTasks((i for i in range(4)), 2, mode)
    assert len(list(tasks)) == 4 + 4 * (mode == "same")
    with pytest.raises(RuntimeError, match="one-shot iterator that an earlier pass used up"):
        list(tasks)


def test_a_generator_left_mid_pass_resumes_where_it_stopped():
    tasks = FineGrainedTasks((i for i in range(4)), 2, "fresh")
    for batch in tasks:
        if batch == 1:
            break
    assert list(tasks) == [2, 3]  # not empty: no error
    assert list(FineGrainedTasks(iter([]), 2)) == []  # an empty first pass is just empty
