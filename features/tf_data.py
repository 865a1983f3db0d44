"""A ``tf.data.Dataset`` over a sample store (needs the ``[tf]`` extra: tensorflow-cpu).

    from features.tf_data import dataset
    ds = dataset("artifacts/features/<fp>/samples.zarr", "training", batch_size=256, seed=0)
    for batch in ds:                      # dict name -> tf.Tensor (256, ...)
        batch["map"]                      # (256, 64, 10, 17) float32, ego frame
    model.fit(ds.map(lambda b: (inputs(b), b["future"])), ...)   # Keras

The elements carry the names, per-sample shapes and dtypes of
:class:`features.dataset.SampleDataset` (float32 features, bool masks, ``index`` int64), with a
leading batch axis. The rows come from :func:`features.numpy_iter.batches`: the Zarr chunks
are streamed (never the whole split), shuffled by blocks of chunks and rows within groups of
``buffer_blocks`` blocks, with an order that depends only on (seed, epoch). As with
``tf.data.Dataset.shuffle``'s default, every new iteration over the dataset (a new epoch,
``.repeat()``) reshuffles: iteration i uses epoch ``epoch + i``; with
``reshuffle_each_iteration=False`` every iteration repeats epoch ``epoch``. Decoding runs in
Python (Zarr + numcodecs) under ``from_generator``; ``prefetch`` overlaps it with the step.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from features import numpy_iter

try:
    import tensorflow as tf
except ImportError as e:  # optional: the core never needs TensorFlow
    raise ImportError("features.tf_data needs TensorFlow: pip install "
                      "'efficient-virtuoso[tf]' (tensorflow-cpu)") from e

__all__ = ["dataset", "element_signature"]


def element_signature(store_path: str | Path, split: str | None = None,
                      names: Sequence[str] | None = None, return_index: bool = True,
                      batched: bool = True) -> dict[str, tf.TensorSpec]:
    """name -> tf.TensorSpec of the dataset's elements (batch axis None when `batched`)."""
    spec = numpy_iter.element_spec(store_path, split, names, return_index)
    lead = (None,) if batched else ()
    return {n: tf.TensorSpec((*lead, *shape), tf.as_dtype(dtype), name=n)
            for n, (shape, dtype) in spec.items()}


def dataset(store_path: str | Path, split: str | None = None, batch_size: int | None = 32,
            *, names: Sequence[str] | None = None, shuffle: bool = True, seed: int = 0,
            epoch: int = 0, reshuffle_each_iteration: bool = True,
            drop_remainder: bool = False, buffer_blocks: int = 16, return_index: bool = True,
            num_shards: int = 1, shard_index: int = 0,
            prefetch: int | None = tf.data.AUTOTUNE) -> tf.data.Dataset:
    """One epoch of a sample-store split as a tf.data.Dataset of dicts name -> tf.Tensor.

    Args:
        store_path, split: a features artifact folder, its ``samples.zarr`` or (split None)
            the split group (:func:`features.numpy_iter.split_group_path`).
        batch_size: samples per element (B, ...); None: one sample per element.
        drop_remainder: drop the short last batch (then the batch axis is static).
        Other arguments: as :func:`features.numpy_iter.batches`; prefetch None: no prefetch.
    """
    signature = element_signature(store_path, split, names, return_index,
                                  batched=batch_size is not None)
    if batch_size is not None and drop_remainder:
        signature = {n: tf.TensorSpec((batch_size, *s.shape[1:]), s.dtype, name=n)
                     for n, s in signature.items()}
    options: dict[str, Any] = dict(names=names, shuffle=shuffle, seed=seed,
                                   drop_remainder=drop_remainder, buffer_blocks=buffer_blocks,
                                   return_index=return_index, num_shards=num_shards,
                                   shard_index=shard_index)
    iterations = itertools.count()

    def generate():
        e = epoch + next(iterations) if reshuffle_each_iteration else epoch
        yield from numpy_iter.batches(store_path, split, batch_size, epoch=e, num_epochs=1,
                                      **options)

    ds = tf.data.Dataset.from_generator(generate, output_signature=signature)
    n = numpy_iter.num_samples(store_path, split)
    if num_shards == 1:
        if batch_size is None:
            count = n
        else:
            count = n // batch_size if drop_remainder else -(-n // batch_size)
        ds = ds.apply(tf.data.experimental.assert_cardinality(count))
    return ds.prefetch(prefetch) if prefetch is not None else ds
