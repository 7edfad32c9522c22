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
- `method="auto"` (the default): the lock-step solver where it is valid, else
  vmapped diffrax solves (see `choose_method` for the rule).
- `method="lockstep"`: the batched Dormand-Prince 5(4) of `_lockstep.py` instead of
  vmapped diffrax solves: every member steps in one `lax.while_loop` over the whole
  batch (per-member steps, saves and status), the batch split over the devices with
  `jax.shard_map` (each device runs its own loop). Several times faster on CPU;
  forward-mode differentiable only.
- `method="lockstep_w"`: the same lock-step design with the
  linearly implicit W-method ROS34PW2 of `_lockstep_w.py` for stiff systems (tethered
  bodies with threads): the matrix is the Jacobian of `vector_field_implicit` where
  the system has an IMEX split (else of `vector_field`), re-formed for the whole
  batch on a batch-global schedule.
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ..systems._base import AbstractSystem
from ._lockstep import check_times, lockstep_dp5
from ._lockstep_w import check_w_options, lockstep_w
from ._lockstep_w_sparse import compressed_jacobian, stiff_structure
from ._simulate import Trajectory, flagging, simulate

__all__ = ["batch_parameters", "choose_method", "simulate_ensemble"]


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
    method: str = "auto",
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
      `jax.lax.map` (default: the whole batch in one vmap; for `"lockstep"`, chunks of
      at most 1000 members per device, which measured fastest on CPU).
    - `shard`: shard the batch over all devices when there is more than one (for
      `"lockstep"`, from 500 members per device on, where it measured faster;
      `"lockstep_w"` is not sharded over CPU host devices, where a sharded batch hung
      in XLA:CPU: run several processes instead). On CPU, several host devices come
      from
      `XLA_FLAGS=--xla_force_host_platform_device_count=N` set before `jax` is
      imported (use N = the number of cores).
    - `method`: `"auto"` (default): `"lockstep"` when the options are its own,
      save times `ts` are given and no input is being differentiated in reverse
      mode (under `jax.grad`: `"vmap"`, which has reverse mode), else `"vmap"`
      (the rule: `kitejax.analysis._ensemble.choose_method`); `"vmap"`
      (vmapped [`simulate`][]: any diffrax solver and adjoint,
      reverse-mode gradients) or `"lockstep"` (the batched Dormand-Prince 5(4) of
      `kitejax.analysis._lockstep`: much faster for large batches, differentiable in
      forward mode only, options `rtol`, `atol`, `dt0`, `max_steps`,
      `stop_at_ground`, `jump_ts`) or `"lockstep_w"` (the batched W-method
      ROS34PW2 of `kitejax.analysis._lockstep_w` for stiff systems, forward mode
      only; the same options and `refresh`, `max_ratio`: iterations between
      Jacobians, step change that re-forms them sooner; `sparse`: the Jacobian's
      pattern probed on the first member, coloured `jvp`s and a reduced `W`, where
      it pays and the inputs are concrete).
    - `simulate_kwargs`: further options of [`simulate`][] (`rtol`, `atol`,
      `max_steps`, `adjoint`, `solver`, ...).

    **Returns:** a [`Trajectory`][] with a leading member axis on every field;
    `success[b]` says whether member `b` finished (read it: failures are not raised,
    a failed member is flagged and the others go on; `throw` is not an option here).
    """
    method = choose_method(
        method, simulate_kwargs, ts, (systems_batched, y0s, controls, t0, t1, ts)
    )
    vmap_kwargs = flagging(simulate_kwargs, "simulate_ensemble")
    # The barrier keeps XLA from fusing the computation of start states made under a
    # caller's jit into their batching: broadcast to a batch of one member, a rotated
    # start attitude came out wrong (jax 0.10.2, CPU; tests/analysis/
    # test_start_state_jit.py).
    y0s = jax.lax.optimization_barrier(jnp.asarray(y0s, dtype=float))
    n = _batch_size(systems_batched, y0s)
    if y0s.ndim == 1:
        y0s = jnp.broadcast_to(y0s, (n, y0s.shape[0]))

    devices = jax.local_devices()  # this process's own (one process: all of them)
    n_dev = _n_devices(method, n, shard, devices)
    lockstep = method in _LOCKSTEP_DEFAULTS
    if lockstep and chunk_size is None:
        chunk_size = _auto_chunk(n, n_dev)
    chunk = n if chunk_size is None else int(chunk_size)
    if chunk < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size!r}")
    # Pad (by repeating the last member) so that chunks and device shards divide the
    # batch evenly; the padding is cut off again before returning.
    unit = int(np.lcm(chunk, n_dev)) if chunk_size is not None else n_dev
    if lockstep and chunk_size is not None:
        unit = chunk * n_dev  # each device runs whole chunks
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
    if lockstep:
        opts = _lockstep_options(simulate_kwargs, method)
        if method == "lockstep_w":
            sparse = opts.pop("sparse")
            opts["structure"] = (
                stiff_structure(sysb, y0b, ctrl, controls_batched, t0) if sparse else None
            )
        ts = jnp.linspace(t0, t1, 201) if ts is None else ts
        check_times(t0, t1, ts, opts["jump_ts"])
        out = _run_lockstep(
            sysb, y0b, ctrl, t0, t1, ts, chunk, controls_batched, n_dev, opts
        )
    elif method == "vmap":
        out = _run(sysb, y0b, ctrl, t0, t1, ts, chunk, controls_batched, vmap_kwargs)
    else:
        raise ValueError(
            f"method must be 'auto', 'vmap', 'lockstep' or 'lockstep_w', got {method!r}"
        )
    return _unpad(out, n)


def choose_method(method: str, simulate_kwargs: dict, ts, inputs) -> str:
    """The ensemble method `method="auto"` stands for (any other `method` is kept).

    `"lockstep"` (the batched Dormand-Prince 5(4), several times faster than vmapped
    diffrax solves on CPU) when all of these hold, else `"vmap"`:

    - the options are the lock-step solver's own (`rtol`, `atol`, `dt0`,
      `max_steps`, `stop_at_ground`, `jump_ts`): a diffrax `solver`, an `adjoint` or
      any other [`simulate`][] option takes `"vmap"`, which honours it;
    - save times `ts` are given (without them `"vmap"` saves only the end state,
      the lock-step solver 201 points: the default keeps `"vmap"`'s shapes);
    - no input is being differentiated in reverse mode where the call sees it:
      under `jax.grad`, `jax.vjp` or `jax.linearize` of a function that calls
      `simulate_ensemble` (also through `jax.vmap`), the inputs are JAX's tracers of
      linearisation and `"vmap"` is taken, which has reverse mode (the lock-step
      loop is forward-mode only). Forward mode (`jax.jvp`, `jax.jacfwd`) keeps
      `"lockstep"`, which has it (vmapped diffrax solves with their default
      adjoint have reverse mode only).

    The one case the rule cannot see: a `jax.jit`-compiled function that calls
    `simulate_ensemble` and is then differentiated in reverse mode from outside
    (`jax.grad(jax.jit(f))`): inside the jit the inputs are plain traced arrays, the
    lock-step solver is taken, and JAX refuses the reverse pass of its
    `lax.while_loop` ("Reverse-mode differentiation does not work for
    lax.while_loop"); pass `method="vmap"` there.
    """
    if method != "auto":
        return method
    if set(simulate_kwargs) - set(_DP5_DEFAULTS):
        return "vmap"
    if ts is None:
        return "vmap"
    if any(_reverse_mode(x) for x in jax.tree_util.tree_leaves(inputs)):
        return "vmap"
    return "lockstep"


def _reverse_mode(x, depth: int = 0) -> bool:
    """Whether `x` is (or wraps, through batching or forward mode) a tracer of
    reverse-mode differentiation: JAX's linearisation (`jax.grad`, `jax.vjp`,
    `jax.linearize`) traces with `LinearizeTracer`s, or with `JVPTracer`s whose
    tangents are partial-evaluation tracers; `jax.jvp` and `jax.jacfwd` with
    `JVPTracer`s whose tangents are values."""
    if not isinstance(x, jax.core.Tracer) or depth > 16:
        return False
    names = {c.__name__ for c in type(x).__mro__}
    if "LinearizeTracer" in names:
        return True
    if "JVPTracer" in names and type(getattr(x, "tangent", None)).__name__ == (
        "JaxprTracer"
    ):
        return True
    inner = [getattr(x, a, None) for a in ("val", "primal")]
    return any(_reverse_mode(v, depth + 1) for v in inner if v is not None)


def _vmapped(controls_batched, t0, t1, ts, kwargs):
    def one(system, y0, ctrl):
        return simulate(system, y0, t0, t1, ts=ts, controls=ctrl, **kwargs)

    c_axis = eqx.if_array(0) if controls_batched else None
    return eqx.filter_vmap(one, in_axes=(eqx.if_array(0), 0, c_axis))


def _map_chunks(fn, sysb, y0b, ctrl, chunk, controls_batched):
    """`fn(systems, y0s, controls)` of a batch, run as `lax.map` over chunks of
    `chunk` members (`None`: one call on the whole batch)."""
    if chunk is None:
        return fn(sysb, y0b, ctrl)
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
        return eqx.filter(fn(eqx.combine(s, static_s), y0, cc), eqx.is_array)

    res = jax.lax.map(body, xs)
    template = eqx.filter_eval_shape(fn, sysb, y0b, ctrl)
    _, static_out = eqx.partition(template, eqx.is_array)
    flat = jax.tree_util.tree_map(lambda x: x.reshape((total,) + x.shape[2:]), res)
    return eqx.combine(flat, static_out)


@eqx.filter_jit
def _run(sysb, y0b, ctrl, t0, t1, ts, chunk, controls_batched, kwargs):
    vm = _vmapped(controls_batched, t0, t1, ts, kwargs)
    return _map_chunks(vm, sysb, y0b, ctrl, chunk, controls_batched)


# Members per lock-step chunk by default: measured on a 2-core CPU (planar 1964-report
# ensemble, experiments/bench_planar_ensemble.py), chunks of 500-1000 members keep a
# chunk's stages in cache and ran 1.5-1.8x faster than one 10,000-member loop.
_LOCKSTEP_CHUNK = 1000
# Fewest members per device for which the lock-step batch is sharded: with 50 per
# device the sharded loop's fixed cost per iteration outweighed the second core, with
# 500 they were even for the planar system and sharding won for the canopy
# (experiments/bench_scaling.py, bench_canopy_ensemble.py).
_LOCKSTEP_SHARD_MIN = 500


def _n_devices(method: str, n: int, shard: bool, devices) -> int:
    """How many of `devices` an ensemble of `n` members is sharded over: all with
    `shard`, except a lock-step batch under `_LOCKSTEP_SHARD_MIN` members per device
    (the sharded loop's per-iteration cost wins there) and `"lockstep_w"` on CPU host
    devices: sharded over two, a 1000-member wind-kite batch hung in XLA:CPU with no
    CPU progress (2026-12-15, also with `--xla_cpu_multi_thread_eigen=false`; not
    tracked down), so it runs on one device there."""
    if not shard or len(devices) == 1:
        return 1
    if method in _LOCKSTEP_DEFAULTS and n < _LOCKSTEP_SHARD_MIN * len(devices):
        return 1
    if method == "lockstep_w" and devices[0].platform == "cpu":
        return 1
    return len(devices)


def _auto_chunk(n: int, n_dev: int) -> int | None:
    """Equal chunks of at most `_LOCKSTEP_CHUNK` members per device (None: one)."""
    per_dev = -(-n // n_dev)
    count = -(-per_dev // _LOCKSTEP_CHUNK)
    return None if count <= 1 else -(-per_dev // count)


_DP5_DEFAULTS = dict(
    rtol=1e-8, atol=1e-10, dt0=None, max_steps=100_000, stop_at_ground=True, jump_ts=None
)
# The lock-step methods, their options and defaults (kitelock: "lockstep_w").
_LOCKSTEP_DEFAULTS = {
    "lockstep": _DP5_DEFAULTS,
    "lockstep_w": {**_DP5_DEFAULTS, "refresh": 20, "max_ratio": 1.0, "sparse": True},
}
_LOCKSTEP_WHAT = {
    "lockstep": "its own Dormand-Prince 5(4)",
    "lockstep_w": "its own W-method ROS34PW2",
}


def _lockstep_options(kwargs, method="lockstep") -> dict:
    defaults = _LOCKSTEP_DEFAULTS[method]
    unknown = sorted(set(kwargs) - set(defaults))
    if unknown:
        raise ValueError(
            f"method={method!r} does not take {unknown} ({_LOCKSTEP_WHAT[method]}, "
            f"forward mode only); options: {sorted(defaults)}. Use "
            f"method='vmap' for other diffrax solvers or adjoints"
        )
    opts = {**defaults, **kwargs, "method": method}
    if opts["jump_ts"] is not None:
        opts["jump_ts"] = jnp.asarray(opts["jump_ts"], dtype=float)
    if method == "lockstep_w":
        check_w_options(opts["refresh"], opts["max_ratio"])
        if not isinstance(opts["sparse"], bool):
            raise ValueError(f"sparse must be True or False, got {opts['sparse']!r}")
    return opts


def _prepared(sysb):
    """`prepare()` of every member of a batched system (a batched prepared one)."""
    return eqx.filter_vmap(lambda s: s.prepare())(sysb)


def _batched_functions(
    sysb, ctrl, controls_batched, stop_at_ground, t0, y0b, jacobian=False
):
    """The vmapped vector field and termination height of a (shard of a) batch, on
    states with the members last, `(n, B)`. Each member's parameter-only work
    (`AbstractSystem.prepare`: mass matrices, their factors) is done here, once per
    solve and before the time loop, as [`simulate`][] does. `jacobian=True` (or a
    `_lockstep_w_sparse.Structure`: compressed by its colouring) also
    returns the batched Jacobian `(t, y) -> (B, n, n)` and time derivative `(t, y) ->
    (n, B)` of the stiff part (`vector_field_implicit` where the system has one,
    else `vector_field`), as a pair."""
    sysb = _prepared(sysb)
    dyn, static = eqx.partition(sysb, eqx.is_array)
    if controls_batched:
        dyn_c, static_c = eqx.partition(ctrl, eqx.is_array)
    else:
        dyn_c, static_c = None, ctrl

    def member(d, dc):
        c = eqx.combine(dc, static_c) if controls_batched else static_c
        return eqx.combine(d, static), c

    c_axis = 0 if controls_batched else None

    def field(t, y):
        def one(d, dc, t_, y_):
            s, c = member(d, dc)
            return s.vector_field(t_, y_, c)

        return jax.vmap(one, in_axes=(0, c_axis, 0, 1), out_axes=1)(dyn, dyn_c, t, y)

    def stiff(d, dc):
        s, c = member(d, dc)
        return getattr(s, "vector_field_implicit", s.vector_field), c

    def jac(t, y):
        def one(d, dc, t_, y_):
            f, c = stiff(d, dc)
            if jacobian is True:
                return jax.jacfwd(lambda x: f(t_, x, c))(y_)
            return compressed_jacobian(lambda x: f(t_, x, c), y_, jacobian)

        return jax.vmap(one, in_axes=(0, c_axis, 0, 1))(dyn, dyn_c, t, y)

    def dfdt(t, y):
        def one(d, dc, t_, y_):
            f, c = stiff(d, dc)
            return jax.jvp(lambda tt: f(tt, y_, c), (t_,), (jnp.ones_like(t_),))[1]

        return jax.vmap(one, in_axes=(0, c_axis, 0, 1), out_axes=1)(dyn, dyn_c, t, y)

    extra = ((jac, dfdt),) if jacobian else ()
    first = eqx.combine(jax.tree_util.tree_map(lambda x: x[0], dyn), static)
    if not (stop_at_ground and first.termination_height(t0, y0b[0]) is not None):
        return (field, None, *extra)

    def height(t, y):
        def one(d, t_, y_):
            return eqx.combine(d, static).termination_height(t_, y_)

        return jax.vmap(one, in_axes=(0, 0, 1))(dyn, t, y)

    return (field, height, *extra)


def _lockstep_shard(sysb, y0b, ctrl, t0, t1, ts, chunk, controls_batched, opts):
    """The lock-step solve of the members on one device, optionally in chunks."""
    jump_ts = opts["jump_ts"]
    solve_opts = {k: opts[k] for k in ("rtol", "atol", "dt0", "max_steps")}
    w = opts["method"] == "lockstep_w"
    if w:
        solve_opts.update(refresh=opts["refresh"], max_ratio=opts["max_ratio"],
                          structure=opts["structure"])  # fmt: skip

    def solve(s, y0, c):
        fns = _batched_functions(
            s,
            c,
            controls_batched,
            opts["stop_at_ground"],
            t0,
            y0,
            jacobian=(opts["structure"] or True) if w else False,
        )
        times = (y0, t0, t1, ts)
        if w:
            field, height, (jac, dfdt) = fns
            return lockstep_w(
                field, jac, height, *times, jump_ts=jump_ts, dfdt=dfdt, **solve_opts
            )
        return lockstep_dp5(*fns, *times, jump_ts=jump_ts, **solve_opts)

    return _map_chunks(solve, sysb, y0b, ctrl, chunk, controls_batched)


@eqx.filter_jit
def _run_lockstep(sysb, y0b, ctrl, t0, t1, ts, chunk, controls_batched, n_dev, opts):
    if n_dev == 1:
        return _lockstep_shard(sysb, y0b, ctrl, t0, t1, ts, chunk, controls_batched, opts)
    per_dev = y0b.shape[0] // n_dev
    chunk = None if (chunk is None or chunk >= per_dev) else chunk
    if chunk is not None and per_dev % chunk:
        raise ValueError(
            f"chunk_size {chunk} must divide the members per device ({per_dev})"
        )
    mesh = Mesh(np.asarray(jax.local_devices()[:n_dev]), ("members",))
    batched = PartitionSpec("members")
    dyn_s, static_s = eqx.partition(sysb, eqx.is_array)
    dyn_c, static_c = eqx.partition(ctrl, eqx.is_array)
    c_spec = batched if controls_batched else PartitionSpec()
    dyn_o, static_o = eqx.partition(opts, eqx.is_array)

    def local(ds, y0, dc, t0_, t1_, ts_, do):
        out = _lockstep_shard(
            eqx.combine(ds, static_s),
            y0,
            eqx.combine(dc, static_c),
            t0_,
            t1_,
            ts_,
            chunk,
            controls_batched,
            eqx.combine(do, static_o),
        )
        return eqx.filter(out, eqx.is_array)

    template = eqx.filter_eval_shape(
        _lockstep_shard, sysb, y0b, ctrl, t0, t1, ts, None, controls_batched, opts
    )
    arrays_out, static_out = eqx.partition(
        template, lambda x: isinstance(x, jax.ShapeDtypeStruct)
    )
    specs = lambda tree, spec: jax.tree_util.tree_map(lambda _: spec, tree)  # noqa: E731
    sharded = jax.shard_map(
        local,
        mesh=mesh,
        in_specs=(
            specs(dyn_s, batched),
            batched,
            specs(dyn_c, c_spec),
            PartitionSpec(),
            PartitionSpec(),
            PartitionSpec(),
            specs(dyn_o, PartitionSpec()),
        ),
        out_specs=specs(arrays_out, batched),
        check_vma=False,
    )
    out = sharded(dyn_s, y0b, dyn_c, t0, t1, ts, dyn_o)
    return eqx.combine(out, static_out)
