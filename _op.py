import jax; jax.config.update("jax_enable_x64", True)
import sys, time, json; sys.path.insert(0, "benchmarks")
import opcount, jaxmech as jm
t = time.time()
rows = opcount.table(names=("five_bar",), derivations=("lean",))
print(json.dumps(rows)); print("time", time.time() - t)
