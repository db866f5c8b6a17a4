import jax; jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp, numpy as np, time
import jaxmech as jm
from jaxmech.integrators import rk4
for form in ("paper",):
  mech = jm.mechanism("five_bar", form, mode=-1.0)
  zero_U = jnp.zeros(mech.n)
  f = lambda t, q, qd: jm.forward_dynamics(mech, q, qd, zero_U)
  @jax.jit
  def run(x0, DT=1e-4, N=10000):
    def body(x, _):
        x = rk4(f, 0.0, x, DT)
        Q = jm.full_coordinates(mech, x[0])
        return x, (jm.energy(mech, x[0], x[1]), jm.kinematics.assembly_margin(mech, Q), x[0], jnp.abs(jm.constraint(mech, Q)).max())
    return jax.lax.scan(body, x0, None, length=N)[1]
  for q0, qd0 in (([-1.2, -1.9],[0.,0.]), ([-1.57,-1.57],[4.,4.]), ([-1.57,-1.57],[6.,-6.])):
    x0 = (jnp.array(q0), jnp.array(qd0))
    t=time.time(); E, marg, q, res = run(x0); E.block_until_ready(); print(time.time()-t)
    E0 = jm.energy(mech, *x0)
    print(q0, qd0, "finite", np.isfinite(marg).sum(), "margin min", np.nanmin(marg), "drift", np.nanmax(np.abs(E-E0))/abs(E0), q.min(0), q.max(0), res.max())
