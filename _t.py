import jax; jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp, numpy as np
import jaxmech as jm
m = jm.mechanism("five_bar")
q0 = np.array(m.geometry.q0)
for w in (0.3, 0.4, 0.5):
    g = np.linspace(-w, w, 41)
    T1, T2 = np.meshgrid(q0[0]+g, q0[1]+g)
    marg = jax.vmap(jax.vmap(lambda a,b: jm.kinematics.assembly_margin(m, jm.full_coordinates(m, jnp.stack([a,b])))))(T1, T2)
    print(w, np.nanmin(marg), np.isnan(marg).sum())
try: jm.check_assembly(m, [np.pi, 0.0])
except ValueError as e: print(e)
# near parallel singularity: stretch distal links: find theta where |AB| = b1+b2 - tiny
