"""AdaTerm (defaults, lr 1e-3) on a scalar λ leaf with a constant gradient: the warm-up, then bang-bang.

The check quoted in experiments/NOTES.md ("Why λ never dips toward 0 at the start"): 300 steps of
gradient +1 on λ's raw parameter (λ = Squmoid(raw), starting at 0.5), then 300 steps of −1, beside a (3,) leaf
with gradient 1. Prints λ after 1, 10, 50, 100 and 300 steps of each phase.

    python experiments/adaterm_scalar/adaterm_scalar_check.py
"""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))


def main():
    import jax.numpy as jnp
    import optax

    from lira_jax import constraints
    from lira_jax.optim import adaterm

    opt = adaterm(learning_rate=1e-3)
    p = {"lam": constraints.bounded_inverse(jnp.float32(0.5)), "w": jnp.zeros(3)}
    state = opt.init(p)
    for grad, steps in ((1.0, 300), (-1.0, 300)):
        for i in range(steps):
            u, state = opt.update({"lam": jnp.float32(grad), "w": jnp.ones(3)}, state, p)
            p = optax.apply_updates(p, u)
            if i + 1 in (1, 10, 50, 100, 300):
                print(f"gradient {grad:+.0f}, step {i + 1:3d}: lambda = {float(constraints.bounded(p['lam'])):.7f}")


if __name__ == "__main__":
    main()
