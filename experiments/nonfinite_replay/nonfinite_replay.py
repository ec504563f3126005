"""Find the train step where a run's numbers first go non-finite, and what in it is non-finite.

Reopens a sweep's run directory (``sweep.json`` and a group's checkpoint after episode E), collects episode E+1
exactly as the run did (the same keys), then replays that episode's minibatches one train step at a time (the
run's own order; ``lira.train_step`` compiled alone instead of inside the replay's ``lax.scan``, so the numbers
can differ from the run's in the last bits). At the first step that ``train_step`` reports as non-finite it
writes: the step's loss terms, which gradient leaves are non-finite (or, with finite gradients, that the
AdaTerm update was), and which rows of the minibatch make the gradient non-finite on their own, with their
disturbances and the adversary's log-density there.

    python experiments/nonfinite_replay/nonfinite_replay.py RUN_OUT [--episode E]
        [--out experiments/nonfinite_replay/results/nonfinite_<name>.json]

RUN_OUT is a sweep's ``--out`` directory that holds a checkpoint after episode E (default: the latest one), e.g.
a run repeated with ``--episodes E --checkpoint-every 1`` up to the episode before the one that went NaN.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))


def _leaf_names(tree):
    import jax

    return [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(tree)[0]]


def _nonfinite_leaves(tree):
    import jax
    import numpy as np

    return [n for n, x in zip(_leaf_names(tree), jax.tree.leaves(tree)) if not np.all(np.isfinite(np.asarray(x)))]


def replay(run_out: str, episode=None, agent_index=None):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from lira_jax import adversary as adv_lib
    from lira_jax import buffer as buffer_lib
    from lira_jax import lira, rollout, sweep, train
    from lira_jax.model import normalize_state

    with open(os.path.join(run_out, "sweep.json")) as f:
        cfg = sweep.SweepConfig.from_record(json.load(f), out=run_out)
    jax.config.update("jax_default_matmul_precision", cfg.matmul_precision)
    found = []
    for g in sweep.group_setups(cfg):
        restored = sweep.restore_group(g, episode)
        if restored is None:
            print(f"{g.dir}: no checkpoint, skipped", file=sys.stderr)
            continue
        ep, agents, buffers, _ = restored
        state = train.GroupState(agents=agents, buffers=buffers)
        pair = jax.vmap(jax.random.split)(rollout.fold_in(g.run_keys, ep))  # as train.run_group does
        state, ro = g.trainer.collect(state, pair[:, 0])
        perm = jax.jit(jax.vmap(buffer_lib.epoch_permutation))(pair[:, 1], state.buffers)
        learner = g.agent.learner
        step = jax.jit(learner.train_step)
        grad = jax.jit(jax.grad(lambda p, h, b, t: learner.loss(p, h, b, t)[0]))
        cfg = learner.config
        for i, lab in enumerate(g.labels):
            if agent_index is not None and i != agent_index:
                continue
            one = lambda t: jax.tree.map(lambda x: x[i], t)  # noqa: E731
            buf, st, p_i = one(state.buffers), one(state.agents.lira), perm[i]
            size = int(buf.size)
            nb = buffer_lib.num_minibatches(size, 32)
            rec = {**lab, "checkpoint_episode": ep, "episode": ep + 1, "minibatches": nb,
                   "collected_d_abs_max": float(np.abs(np.asarray(ro.disturbance)[:, i]).max()),
                   "collected_d_std": float(np.asarray(ro.disturbance)[:, i].std()), "first_nonfinite": None}
            for j in range(nb):
                rows, mask = buffer_lib.minibatch(buf, p_i, jnp.int32(j), 32)
                batch = lira.Batch(rows.s, rows.a, rows.s_next, rows.r, rows.d, mask)
                new, m = step(st, batch)
                if float(m["nonfinite"]) == 0:
                    st = new
                    continue
                g_all = grad(st.params, st.hyper, batch, st.step)
                bad_rows = []
                for r in np.flatnonzero(np.asarray(mask)):
                    # the row alone: a minibatch of copies of it (masking the others out is not enough, since
                    # 0 × NaN = NaN in a masked mean)
                    alone = jax.tree.map(lambda x: jnp.broadcast_to(x[r], x.shape), batch)
                    g_r = grad(st.params, st.hyper, alone, st.step)
                    if _nonfinite_leaves(g_r):
                        raw = learner.adversary.apply(st.params["adversary"], normalize_state(cfg, rows.s[r]))
                        log_q = adv_lib.log_prob(learner.adversary, raw, rows.d[r], st.hyper.d_max)
                        bad_rows.append({"row": int(r), "buffer_index": int(p_i[j * 32 + r]), "d": np.asarray(
                            rows.d[r]).tolist(), "log_q": float(log_q), "raw_adversary_abs_max": float(
                            jnp.max(jnp.abs(raw))), "nonfinite_grad_leaves": _nonfinite_leaves(g_r),
                            **({"raw_adversary": np.asarray(raw).tolist()} if not np.isfinite(float(log_q)) else {})})
                rec["first_nonfinite"] = {
                    "minibatch": j, "train_step": int(st.step),
                    "metrics": {k: float(v) for k, v in m.items()},
                    "nonfinite_grad_leaves": _nonfinite_leaves(g_all),
                    "update_nonfinite_with_finite_grads": not _nonfinite_leaves(g_all),
                    "rows_nonfinite_alone": bad_rows,
                    "params_abs_max": {n: float(np.abs(np.asarray(x)).max()) for n, x in
                                       zip(_leaf_names(st.params), jax.tree.leaves(st.params))},
                }
                break
            found.append(rec)
    return found


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_out")
    ap.add_argument("--episode", type=int, default=None, help="the checkpoint to start from (default: latest)")
    ap.add_argument("--agent", type=int, default=None, help="only this agent index of each group")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    res = replay(args.run_out, args.episode, args.agent)
    text = json.dumps(res, indent=1)
    if args.out:
        from lira_jax.runio import write_text_atomic
        write_text_atomic(args.out, text + "\n")
    print(text)


if __name__ == "__main__":
    main()
