import jax; jax.config.update("jax_enable_x64", True)
import numpy as np, time, jaxmech as jm
from tuning import Objective, tune
m = jm.mechanism("five_bar")
g = m.geometry
init = jm.Gains(Lambda=np.diag([6.0, 6.0]), K=np.diag([20.0, 20.0]), eps=0.25)
ref = jm.setpoint(g.q_target, [5.0, -2.0])
names = ("Lambda_11", "Lambda_12", "Lambda_21", "Lambda_22", "K_11", "K_12", "K_21", "K_22", "eps", "alpha_bar")
t = time.time()
r = tune(m, Objective.preset("fast"), ref, names=names, init=init, steps=3, t_final=0.3, dt=2e-4)
print("time", time.time() - t)
print("gains", r.gains.as_dict())
print("losses", [round(h["loss"], 5) for h in r.history])
