"""Ensembles: many systems (parameter sets) and initial states simulated at once.

`simulate_ensemble` is `eqx.filter_vmap` over [`simulate`][] (the physics is written
for one flight; batching is vmap's job). Each member reports its own `success`,
`impacted` and `result`, so one failing member never stops the batch. Options:

- `chunk_size`: run the batch as a `jax.lax.map` over chunks of vmapped members
  (bounded memory; a vmapped adaptive solve runs until its slowest member finishes,
  so chunks also stop fast members from paying for slow ones in other chunks).
- Several devices: the batch axis is sharded over a 1-D `jax.sharding.Mesh` of all
  devices (members padded to a multiple of the device count); on one device this is
  plain vmap.
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ..systems._base import AbstractSystem
from ._simulate import Trajectory, simulate

__all__ = ["batch_parameters", "simulate_ensemble"]


def batch_parameters(
    system: AbstractSystem, names: Sequence[str], values
) -> AbstractSystem:
    """A batched system: `values[b]` replaces the named parameters in member `b`.

    **Arguments:**

    - `system`: the base system.
    - `names`: parameter names (see `system.parameter_names()`).
    - `values`: array of shape `(members, len(names))`.

    **Returns:** the system with a leading batch axis on every array leaf (the input
    of [`simulate_ensemble`][]).
    """
    values = jnp.asarray(values, dtype=float)
    if values.ndim != 2 or values.shape[1] != len(names):
        raise ValueError(
            f"values must have shape (members, {len(names)}) for {list(names)}, got "
            f"{values.shape}"
        )
    return eqx.filter_vmap(lambda v: system.with_parameters(names, v))(values)


def _batch_size(systems_batched, y0s) -> int:
    sizes = {
        x.shape[0]
        for x in jax.tree_util.tree_leaves(eqx.filter(systems_batched, eqx.is_array))
        if x.ndim > 0
    }
    if y0s.ndim == 2:
        sizes.add(y0s.shape[0])
    if len(sizes) != 1:
        raise ValueError(
            f"inconsistent ensemble sizes {sorted(sizes)}: every array leaf of "
            f"systems_batched and y0s (if 2-D) needs the same leading batch axis"
        )
    return sizes.pop()


def _pad(tree, n_pad):
    def pad(x):
        if not eqx.is_array(x) or n_pad == 0:
            return x
        reps = jnp.repeat(x[-1:], n_pad, axis=0)
        return jnp.concatenate([x, reps], axis=0)

    return jax.tree_util.tree_map(pad, tree)


def _unpad(tree, n):
    return jax.tree_util.tree_map(lambda x: x[:n] if eqx.is_array(x) else x, tree)


def simulate_ensemble(
    systems_batched: AbstractSystem,
    y0s,
    t0,
    t1,
    *,
    ts=None,
    controls=None,
    controls_batched: bool = False,
    chunk_size: int | None = None,
    shard: bool = True,
    **simulate_kwargs,
) -> Trajectory:
    """Simulate an ensemble of systems and/or initial states.

    **Arguments:**

    - `systems_batched`: a system whose every array leaf has a leading batch axis
      (e.g. from [`batch_parameters`][] or `eqx.filter_vmap` of a constructor).
    - `y0s`: initial states, `(members, n)`, or one `(n,)` state for all members.
    - `t0`, `t1`, `ts`: as for [`simulate`][] (shared by all members).
    - `controls`: shared controls, or batched ones (leading axis on every array leaf)
      with `controls_batched=True`.
    - `chunk_size`: members per vmapped chunk, chunks run sequentially by
      `jax.lax.map` (default: the whole batch in one vmap).
    - `shard`: shard the batch over all devices when there is more than one.
    - `simulate_kwargs`: further options of [`simulate`][] (`rtol`, `atol`,
      `max_steps`, `adjoint`, `solver`, ...).

    **Returns:** a [`Trajectory`][] with a leading member axis on every field;
    `success[b]` says whether member `b` finished (read it: failures are not raised).
    """
    y0s = jnp.asarray(y0s, dtype=float)
    n = _batch_size(systems_batched, y0s)
    if y0s.ndim == 1:
        y0s = jnp.broadcast_to(y0s, (n, y0s.shape[0]))

    devices = jax.devices()
    n_dev = len(devices) if shard else 1
    chunk = n if chunk_size is None else int(chunk_size)
    if chunk < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size!r}")
    # Pad (by repeating the last member) so that chunks and device shards divide the
    # batch evenly; the padding is cut off again before returning.
    unit = int(np.lcm(chunk, n_dev)) if chunk_size is not None else n_dev
    total = -(-n // unit) * unit
    sysb, y0b = _pad((systems_batched, y0s), total - n)
    ctrl = _pad(controls, total - n) if controls_batched else controls

    if n_dev > 1:
        mesh = Mesh(np.asarray(devices), ("members",))
        sharding = NamedSharding(mesh, PartitionSpec("members"))
        sysb, y0b = jax.tree_util.tree_map(
            lambda x: jax.device_put(x, sharding) if eqx.is_array(x) else x, (sysb, y0b)
        )
    ts = None if ts is None else jnp.asarray(ts, dtype=float)
    t0 = jnp.asarray(t0, dtype=float)
    t1 = jnp.asarray(t1, dtype=float)
    chunk = None if (chunk_size is None or chunk >= total) else chunk
    out = _run(sysb, y0b, ctrl, t0, t1, ts, chunk, controls_batched, simulate_kwargs)
    return _unpad(out, n)


def _vmapped(controls_batched, t0, t1, ts, kwargs):
    def one(system, y0, ctrl):
        return simulate(system, y0, t0, t1, ts=ts, controls=ctrl, **kwargs)

    c_axis = eqx.if_array(0) if controls_batched else None
    return eqx.filter_vmap(one, in_axes=(eqx.if_array(0), 0, c_axis))


@eqx.filter_jit
def _run(sysb, y0b, ctrl, t0, t1, ts, chunk, controls_batched, kwargs):
    vm = _vmapped(controls_batched, t0, t1, ts, kwargs)
    if chunk is None:
        return vm(sysb, y0b, ctrl)
    total = y0b.shape[0]
    k = total // chunk

    def split(x):
        return x.reshape((k, chunk) + x.shape[1:]) if eqx.is_array(x) else x

    dyn_s, static_s = eqx.partition(sysb, eqx.is_array)
    dyn_c, static_c = eqx.partition(ctrl, eqx.is_array)
    xs = (
        jax.tree_util.tree_map(split, dyn_s),
        split(y0b),
        jax.tree_util.tree_map(split, dyn_c) if controls_batched else None,
    )

    def body(args):
        s, y0, c = args
        cc = eqx.combine(c, static_c) if controls_batched else ctrl
        return eqx.filter(vm(eqx.combine(s, static_s), y0, cc), eqx.is_array)

    res = jax.lax.map(body, xs)
    template = eqx.filter_eval_shape(vm, sysb, y0b, ctrl)
    _, static_out = eqx.partition(template, eqx.is_array)
    flat = jax.tree_util.tree_map(lambda x: x.reshape((total,) + x.shape[2:]), res)
    return eqx.combine(flat, static_out)
