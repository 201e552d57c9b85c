"""The one way into the data: whatever a user passes (one `Trajectory`, a batched one, or a
list of them) becomes a checked list of single experiments, in the lab convention.

Every public entry point that takes data calls `experiments` (or `as_batch`), so that the same
mistake gives the same error everywhere.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import numpy as np

from .trajectory import LAB, Trajectory, stack

#: Fewer samples than this leave nothing to fit or judge.
MIN_SAMPLES = 10


def experiments(
    data: Trajectory | Sequence[Trajectory],
    *,
    single: bool = False,
    lab: bool = True,
    min_samples: int = MIN_SAMPLES,
    same_hold: bool = True,
    what: str = "data",
) -> list[Trajectory]:
    """The experiments of `data`, checked, one unbatched `Trajectory` each.

    **Arguments:**

    - `data`: one `Trajectory`, a batched one (padded experiments are unpadded), or a
      sequence of unbatched ones.
    - `single`: the caller takes exactly one experiment.
    - `lab`: convert to the lab convention (`Trajectory.to_lab`); False keeps the data's own.
    - `min_samples`: the fewest samples an experiment may have.
    - `same_hold`: require one `hold` for all (False where the caller reads the hold itself).
    - `what`: the argument's name, as the caller's errors should say it.

    **Returns:** a non-empty list of unbatched trajectories (sharing one `hold`, unless
    `same_hold` is False).

    **Raises:** `TypeError` for anything that is not a `Trajectory` (or a sequence of them);
    `ValueError` for no experiments, too few samples, mixed holds, or several experiments where
    one is taken.
    """
    if isinstance(data, Trajectory):
        trajs = data.unpad() if data.batch_shape else [data]
    elif isinstance(data, (str, bytes, np.ndarray, jax.Array)) or not isinstance(data, Sequence):
        raise TypeError(
            f"`{what}` must be a Trajectory or a list of them, got a {type(data).__name__}; "
            "read a file with `read_trajectory`, or build one with `Trajectory(t, q, v)`."
        )
    else:
        trajs = list(data)
    if not trajs:
        raise ValueError(f"`{what}` holds no experiments.")
    for i, tr in enumerate(trajs):
        if not isinstance(tr, Trajectory):
            raise TypeError(
                f"experiment {i} of `{what}` is a {type(tr).__name__}, not a Trajectory."
            )
        if tr.batch_shape:
            raise ValueError(
                f"experiment {i} of `{what}` is batched; pass a list of single experiments "
                "(`batch.unpad()`)."
            )
        if tr.n_samples < min_samples:
            raise ValueError(
                f"experiment {i} of `{what}` has {tr.n_samples} samples; at least "
                f"{min_samples} are needed."
            )
    holds = sorted({tr.hold for tr in trajs})
    if same_hold and len(holds) != 1:
        raise ValueError(
            f"the experiments of `{what}` must share one `hold`, got {holds}; read the files "
            "with the same `hold`."
        )
    if single and len(trajs) != 1:
        raise ValueError(
            f"`{what}` must be one experiment, got {len(trajs)}; pass them one at a time."
        )
    return [tr.to_lab() for tr in trajs] if lab else trajs


def as_batch(
    data: Trajectory | Sequence[Trajectory],
    *,
    min_samples: int = MIN_SAMPLES,
    what: str = "data",
) -> Trajectory:
    """`data` as one batched `Trajectory` (padded to a common length) in the lab convention,
    checked as `experiments` checks it. A batch passed in is kept as it is, not re-stacked."""
    if isinstance(data, Trajectory) and data.batch_shape:
        if len(data.batch_shape) != 1:
            raise ValueError(f"`{what}` must have one batch axis, got {data.batch_shape}.")
        counts = np.asarray(data.valid()).sum(axis=-1)
        for i, n in enumerate(counts):
            if 0 < n < min_samples:  # rows with no real sample pad a batch (`shard_batch`)
                raise ValueError(
                    f"experiment {i} of `{what}` has {n} samples; at least {min_samples} "
                    "are needed."
                )
        return data if data.convention == LAB else data.to_lab()
    return stack(experiments(data, min_samples=min_samples, what=what))
