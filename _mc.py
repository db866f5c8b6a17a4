import jax; jax.config.update("jax_enable_x64", True)
import numpy as np, time, jaxmech as jm
m = jm.mechanism("five_bar")
g = m.geometry
G = jm.Gains(Lambda=np.array([[6.0, 1.5], [-1.0, 5.0]]), K=np.array([[20.0, 4.0], [-3.0, 15.0]]), eps=0.25)
ref = jm.quintic(g.q0, g.q_target, 0.25, lambda_d=[5.0, -2.0])
t = time.time()
r = jm.monte_carlo(m, G, ref, jm.paper.robustness_spread(m), 8, seed=0, t_final=0.3, dt=2e-4, save_dt=0.01)
print("time", time.time() - t)
print({k: (float(np.nanmedian(v)), float(np.nanmax(v))) for k, v in r.metrics.items()} if hasattr(r, "metrics") else r)
print("status", getattr(r, "status", None))
