"""The prefetching replay-buffer hook's batches."""

import pytest
import torch
from tensordict import TensorDict


def test_prefetching_sampler_serves_fresh_uniform_batches():
    from torchrl.data import (
        LazyTensorStorage,
        TensorDictPrioritizedReplayBuffer,
        TensorDictReplayBuffer,
    )

    from torchrl_sc.trainers.hybrid import PrefetchReplayBufferTrainer

    torch.manual_seed(6)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(1000))
    hook = PrefetchReplayBufferTrainer(rb, batch_size=8, prefetch=16)
    assert hook.prefetches
    hook.extend(TensorDict(x=torch.zeros(100), batch_size=[100]))
    first = [hook.sample(None) for _ in range(3)]
    assert all(b.batch_size == (8,) and bool((b["x"] == 0).all()) for b in first)
    # rows already drawn are dropped on extend: the next batches can see the new data
    hook.extend(TensorDict(x=torch.ones(900), batch_size=[900]))
    seen = torch.cat([hook.sample(None)["x"] for _ in range(50)])
    assert 0.8 < seen.mean() < 0.98  # 900 of 1000 rows are ones
    # 50 batches from 4 buffer calls, not 50
    assert len(hook._queue) == 14
    with pytest.raises(ValueError, match="prefetch"):
        PrefetchReplayBufferTrainer(rb, batch_size=8, prefetch=0)
    prb = TensorDictPrioritizedReplayBuffer(alpha=0.7, beta=0.5, storage=LazyTensorStorage(100))
    assert not PrefetchReplayBufferTrainer(prb, batch_size=8).prefetches
