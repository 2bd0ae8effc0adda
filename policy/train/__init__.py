"""tactilab.policy.train: training jobs of the diffusion policy (issue 4, "Training jobs").

Modules (one concept each):

- :mod:`.trainer` — ``TrainConfig`` and ``train(config)``: datasets, AdamW, cosine LR with
  warm-up, EMA, gradient clipping, bf16 autocast on CUDA, seeded; checkpoints, metrics,
  status in the run folder; exact resume after a kill.
- :mod:`.ddp` — the same through ``torchrun`` (DistributedDataParallel; nccl / gloo).
- :mod:`.evaluation` — action error of sampled actions (mm, degrees) on the test split.
- :mod:`.optim` — the LR schedule and the EMA of the weights.
- :mod:`.checkpoint` — atomic files, RNG states, loading a trained policy back.
- :mod:`.runlog` — ``metrics.jsonl`` and ``status.json`` (what a dashboard reads).
- :mod:`.jobs` — start a training run as a background process, read and cancel it.
- :mod:`.bench` — training throughput (``samples_per_s``).

Nothing is imported here, so ``import tactilab.policy.train.runlog`` stays light.
"""
