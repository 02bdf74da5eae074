"""ReptileOptimizer under DistributedDataParallel (gloo, 2 CPU processes).

DDP averages the gradients of the ranks' equal batches, so every rank takes the same inner
steps and meta steps as one process on the concatenated batch: ranks stay bit-identical and
match that single-process run.
"""

import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from torch.utils.data import DataLoader, DistributedSampler, TensorDataset

from reptile_opt import FineGrainedTasks, ReptileOptimizer

WORLD, STEPS, BATCH = 2, 3, 2


def data():
    g = torch.Generator().manual_seed(0)
    return TensorDataset(torch.randn(12, 3, generator=g), torch.randn(12, 1, generator=g))


def model():
    torch.manual_seed(0)
    return torch.nn.Sequential(torch.nn.Linear(3, 5), torch.nn.Tanh(), torch.nn.Linear(5, 1))


def worker(rank, init_file, out_dir):
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=WORLD)
    net = torch.nn.parallel.DistributedDataParallel(model())
    opt = ReptileOptimizer(torch.optim.SGD(net.parameters(), lr=0.1), STEPS, meta_lr=0.5)
    sampler = DistributedSampler(data(), num_replicas=WORLD, rank=rank, shuffle=False)
    for x, y in FineGrainedTasks(DataLoader(data(), batch_size=BATCH, sampler=sampler), STEPS):
        opt.zero_grad()
        torch.nn.functional.mse_loss(net(x), y).backward()
        opt.step()
    torch.save([p.detach() for p in net.module.parameters()], f"{out_dir}/rank{rank}.pt")
    dist.destroy_process_group()


def test_ranks_stay_in_sync_and_match_one_process(tmp_path):
    mp.spawn(worker, args=(str(tmp_path / "init"), str(tmp_path)), nprocs=WORLD, join=True)
    ranks = [torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in range(WORLD)]
    for a, b in zip(*ranks):
        assert torch.equal(a, b)

    single = model()
    opt = ReptileOptimizer(torch.optim.SGD(single.parameters(), lr=0.1), STEPS, meta_lr=0.5)
    x, y = data().tensors
    per_rank = [torch.arange(r, len(x), WORLD) for r in range(WORLD)]  # DistributedSampler's order
    batches = [torch.cat([idx[i:i + BATCH] for idx in per_rank]) for i in range(0, len(per_rank[0]), BATCH)]
    for index in FineGrainedTasks(batches, STEPS):
        opt.zero_grad()
        torch.nn.functional.mse_loss(single(x[index]), y[index]).backward()
        opt.step()
    assert opt.meta_step_count == 3
    for a, b in zip(ranks[0], single.parameters()):
        torch.testing.assert_close(a, b.detach(), rtol=1e-6, atol=1e-7)
