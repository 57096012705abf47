"""The training data path: manifest rows to model-ready batches, without the harness.

Modules, one concern each (the bottom layer of :mod:`tsfreq.training`; it imports
nothing from the harness, the models, AutoVLA or the toy):

* :mod:`~tsfreq.training.data.anchors`: open a manifest partition, anchor rows and camera refs;
* :mod:`~tsfreq.training.data.frames`: read and decode the referenced images (JPEG, byte ranges);
* :mod:`~tsfreq.training.data.cache`: a bounded frame cache;
* :mod:`~tsfreq.training.data.buffers`: reusable decode buffers handed to torch;
* :mod:`~tsfreq.training.data.samples`: per-contract sample assembly (images, ego state, targets);
* :mod:`~tsfreq.training.data.datasets`: the torch Datasets and ``collate``;
* :mod:`~tsfreq.training.data.sharding`: deterministic epoch orders and shards.

torch is imported only by the modules that need it (buffers, samples, datasets).
"""
