"""Worker for the multi-process and sharded Monte Carlo tests (run as a subprocess).

python _mc_worker.py OUT.npz single|sharded
python _mc_worker.py OUT.npz split ADDRESS NPROC PID
"""

import math
import pathlib
import sys

import jax

jax.config.update("jax_enable_x64", True)
if sys.argv[2] == "split":  # JAX's runtime starts before kitejax is imported
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(sys.argv[3], num_processes=int(sys.argv[4]),
                               process_id=int(sys.argv[5]))  # fmt: skip

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import kitejax as kj  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[2]
VARS = [
    kj.Variable("C_T", kj.Normal(1.08, 0.05)),
    kj.Variable("dCN_dalpha", kj.TruncatedNormal(-0.676, 0.05, -0.9, -0.5)),
    kj.Variable("release.alpha_deg", kj.Uniform(5.0, 15.0)),
]
N, SEED = 11, 7


def run(**kw):
    system = kj.load_system(ROOT / "data" / "systems" / "planar_1964.toml")
    y0 = system.initial_state(math.radians(10.0))
    design = kj.sample_design(VARS, N, SEED)
    return kj.run_montecarlo(system, y0, design, 0.0, 20.0, chunk_size=4,
                             progress=False, ts=jnp.linspace(0.0, 20.0, 41),
                             rtol=1e-8, atol=1e-10, **kw)  # fmt: skip


def save(path, res, **extra):
    np.savez(path, values=res.design.values, success=res.success,
             **{f"q_{k}": v for k, v in res.quantities.items()}, **extra)  # fmt: skip


def main():
    out, mode = sys.argv[1], sys.argv[2]
    if mode == "split":
        assert jax.process_count() == int(sys.argv[4])
        assert jax.process_index() == int(sys.argv[5])
        # Record which members this process simulates itself.
        from kitejax.analysis import _montecarlo

        ran, inner = [], _montecarlo._run_local
        _montecarlo._run_local = lambda *a: ran.append(a[2].values) or inner(*a)
        res = run(split_processes=True)
        save(out, res, process_count=jax.process_count(), ran=ran[0])
        jax.distributed.shutdown()
    elif mode == "sharded":
        assert len(jax.devices()) == 4, jax.devices()
        save(out, run(shard=True), unsharded=run(shard=False).quantities[
            "swing_amplitude_deg"])  # fmt: skip
    else:
        save(out, run())


if __name__ == "__main__":
    main()
