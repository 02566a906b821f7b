"""The CP-PSO fitness with and without the settle window after T (``rollout.motion_only``):
seconds per swarm evaluation (batch 64, float64), interleaved, median of 3, and the largest
relative difference of E_vib (0: bitwise equal).

Usage::

    python benchmarks/bench_settle.py
"""
import time, jax, numpy as np, jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
from flexjax import rollout
from flexjax.io import config as cfgmod
from flexjax.experiments import make_setup, make_problem
for name in ("fast_a", "paper_a"):
    cfg = cfgmod.load_config(name); setup = make_setup(cfg); p = make_problem(setup)
    x = jnp.asarray(np.random.default_rng(0).uniform(-0.03, 0.03, (64, 10, 4)))
    fns = {k: jax.jit(jax.vmap(lambda xi, q=q: rollout.simulate(q, xi, tip=False).residual_vibration_energy)).lower(x).compile()
           for k, q in (("with settle", p), ("motion only", rollout.motion_only(p)))}
    ts = {k: [] for k in fns}
    for rep in range(3):
        for k, f in fns.items():
            t0 = time.perf_counter(); jax.block_until_ready(f(x)); ts[k].append(time.perf_counter() - t0)
    med = {k: float(np.median(v)) for k, v in ts.items()}
    print(name, {k: f"{v:.3f} s" for k, v in med.items()}, "speedup", f"{med['with settle'] / med['motion only']:.2f}x",
          "steps", p.n_steps, "+", p.n_settle, "max diff", float(jnp.max(jnp.abs(fns['with settle'](x) / fns['motion only'](x) - 1))))
