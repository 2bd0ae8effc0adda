"""tactilab.policy.data: from recorded episodes to training samples.

Modules (one concept each):

- :mod:`.downsample` — align every stream to one rate f_ds by time stamp (eq. 4.3).
- :mod:`.preprocess` — recorded frames → policy image shapes (thesis Tables 5.3 / 5.5), ``ImageSpec``.
- :mod:`.normalize` — min-max low-dim (eq. 4.5/4.8), mean/std images (eq. 4.6), saved with the policy.
- :mod:`.augment` — RandomCrop, ColorJitter, RandomAutoContrast, Gaussian noise on torch batches.
- :mod:`.split` — the thesis' per-pose train/test split (§5.3.1).
- :mod:`.sequence_dataset` — eq. 4.4 observation/action sequences as a torch ``Dataset``.
- :mod:`.synthetic` — in-memory ``EpisodeSource`` and synthetic demos (tests, benchmark).
- :mod:`.loader_bench` — loader throughput (``samples_per_s``).

Nothing is imported here, so ``import tactilab.policy.data.split`` stays light.
"""
