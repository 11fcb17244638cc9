"""Generate notebooks/explore.ipynb: ``python notebooks/make_explore.py`` writes the cells,
``--execute`` also runs them (nbclient, the default budgets) and stores the outputs, as the
committed notebook is."""

from __future__ import annotations

import pathlib

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

CELLS = [
    ("md", """# Exploring reward machines with rmjax

This notebook walks through the library end to end on the office world:

1. write a reward machine (RM) in the native `.rm` format and draw it;
2. wrap the office world with it (the RM product wrapper) and step through an optimal episode;
3. train tabular Q-learning on that RM briefly with CPB (cross-product baseline) and CRM
   (counterfactual experiences), several seeds in one vmapped call;
4. plot the learning curves and compare the two.

Budgets are small so that it runs in a minute or two on a laptop CPU. Set the environment
variables `RMJAX_NOTEBOOK_STEPS` / `RMJAX_NOTEBOOK_SEEDS` to change them (the test suite
shrinks them to run the notebook headless). It uses the public API: `rmjax.rm`, `rmjax.envs`
and `rmjax.run`."""),
    ("code", """import os
import pathlib
import tempfile

# Import rmjax before any JAX computation: it fixes how many CPU devices JAX exposes
# (RMJAX_CPU_DEVICES, default 1; the CLI uses the other cores with one process per core).
import rmjax
import jax
import numpy as np
import pandas as pd
import matplotlib.pyplot as plt

STEPS = int(os.environ.get("RMJAX_NOTEBOOK_STEPS", "40000"))  # environment steps per seed
SEEDS = int(os.environ.get("RMJAX_NOTEBOOK_SEEDS", "4"))
print(f"{STEPS:,} steps x {SEEDS} seeds per algorithm; JAX devices: {jax.devices()}")"""),
    ("md", """## 1. A reward machine in the native format

Deliver the mail: pick up the mail (`e`), then go to the office (`g`), never stepping on a
plant (`n`). Labels no edge covers (a plant) *fall off* the RM: the episode ends with reward 0.
The office propositions are `a b c d` (the four corners), `e` mail, `f` coffee, `g` office,
`n` plants (see `rmjax/envs/office.py`)."""),
    ("code", """RM_TEXT = '''
rm deliver_mail
props e g n
states start has_mail
initial start
terminal done
unmatched fall-off

start    -> start    : !e & !n
start    -> has_mail : e & !n
has_mail -> has_mail : !g & !n
has_mail -> done     : g & !n        reward 1
'''
work = pathlib.Path(tempfile.mkdtemp())
rm_path = work / "deliver_mail.rm"
rm_path.write_text(RM_TEXT)

from rmjax import rm as rm_lib

machine = rm_lib.load(rm_path)
print(machine.name, "states:", machine.states, "terminal:", machine.terminal)
for edge in machine.edges:
    print(f"  {edge.source} -> {edge.target} : {edge.formula_text}  reward {edge.reward.to_text()}")
print("RS potentials (Phi = V, gamma_rs = 0.9):", rm_lib.potentials(machine, 0.9))"""),
    ("md", """Draw it (what `rmjax rm dot deliver_mail.rm -o rm.svg` writes). `rm_lib.draw` uses
Graphviz's `dot` program where it is installed and draws with matplotlib otherwise, so this
works without Graphviz; `rm_lib.to_dot(machine)` gives the DOT text."""),
    ("code", """from IPython.display import SVG, display

svg_path = work / "deliver_mail.svg"
engine = rm_lib.draw(machine, svg_path)
print("drawn by", engine)
display(SVG(filename=str(svg_path)))"""),
    ("md", """## 2. Wrap the office world with the RM

Every office task takes an `rm` option: an RM file (or a built-in RM's name) over the office
propositions replaces the task's own RM, while the office world, its labelling function and
its defaults stay. Ours replaces `office-t2`'s, which is the same task as the original
authors wrote it; the compiled tables say whether we wrote it the same way.

The product wrapper (`RMProductEnv`, what `rmjax.envs.make` returns) appends the one-hot RM
state to the observation, pays the RM's reward, and exposes what CRM needs (`info["crm"]`: the
RM step from *every* RM state)."""),
    ("code", """import rmjax.envs
from rmjax.envs import office

ENV, ENV_OPTIONS = "office-t2", {"rm": str(rm_path)}
env = rmjax.envs.make(ENV, **ENV_OPTIONS)
task = env.task
print(f"{ENV} with the RM of {rm_path.name} ({machine.name})")
print("observation:", env.observation_size, "=", env.env_observation_size, "(grid) +",
      env.num_rm_states, "(RM one-hot); actions:", env.unwrapped.num_actions)

ours, theirs = rm_lib.compile_tables(machine), rm_lib.compile_tables(rm_lib.builtin("office_t2"))
print("the same tables as the built-in office_t2:", ours.props == theirs.props and
      all(np.array_equal(getattr(ours, f), getattr(theirs, f))
          for f in ("next_state", "reward_const", "falls_off")))"""),
    ("md", """The exact oracle (value iteration on the product MDP) gives a shortest successful
episode; step the wrapped environment along it and watch the RM state."""),
    ("code", """from rmjax.envs.grid_oracle import oracle_for_task

oracle = oracle_for_task(task)
actions = oracle.optimal_paths[0]
print(f"shortest episode: {len(actions)} steps; optimal reward per step {oracle.optimal_reward_per_step:.4f}")

step = jax.jit(env.step)
state = env.reset(jax.random.PRNGKey(0))
names = list(task.rm.state_names) + ["(terminal)"]
trace = []
for t, a in enumerate(actions):
    u = int(state.info["rm_state"])
    state = step(state, jax.numpy.int32(a))
    tr = state.info["transition"]
    cell = office.cell_from_obs(tr["next_obs_env"])
    u2 = min(int(tr["next_rm_state"]), len(names) - 1)
    trace.append({"t": t + 1, "action": "urdl"[a], "xy": office.xy_of(int(cell)),
                  "rm": f"{names[u]} -> {names[u2]}", "reward": float(state.reward),
                  "done": bool(state.done)})
trace = pd.DataFrame(trace)
moved = trace.rm.str.split(" -> ").str[0] != trace.rm.str.split(" -> ").str[1]
trace[(trace.reward != 0) | moved]"""),
    ("md", """## 3. Train CPB and CRM on our RM

`rmjax.run` trains as `rmjax train` does: all seeds of one configuration in one vmapped call,
from the task's defaults (SPEC 2.3: Q-learning, lr 0.5, epsilon 0.1, optimistic init 2.0,
gamma 0.9), with keyword arguments as `--set` overrides; `env_options` carries our RM file.
It returns the resolved config, a summary and the learning curve as a DataFrame. The office
tasks' curves are normalised by the exact oracle of the RM being trained."""),
    ("code", """import time

results = {}
for algo in ("cpb", "crm"):
    t0 = time.perf_counter()
    res = rmjax.run(ENV, algo=algo, seeds=SEEDS, steps=STEPS, env_options=ENV_OPTIONS,
                    eval_points=20)
    results[algo] = res.curve
    print(f"{algo}: {time.perf_counter() - t0:.1f} s, RM {pathlib.Path(res.config.env_options['rm']).name}; "
          f"final normalised reward per step (median over seeds) "
          f"{res.summary['normalized_reward_per_step']['median']:.3f}")
results["crm"].groupby("seed").tail(1)[["seed", "step", "rm", "reward_per_step",
                                        "normalized_reward_per_step"]]"""),
    ("md", """## 4. Learning curves and comparison

The running average of reward per step of the epsilon-greedy training episodes, divided by the
expected reward per step of the optimal policy with the same epsilon; mean over seeds with the
25th-75th percentile band (what `rmjax sweep`'s report plots)."""),
    ("code", """METRIC = "normalized_reward_per_step"
fig, ax = plt.subplots(figsize=(6.4, 4))
for algo, df in results.items():
    by_step = df.groupby("step")[METRIC]
    mean = by_step.mean()
    ax.plot(mean.index, mean, label=algo)
    ax.fill_between(mean.index, by_step.quantile(0.25), by_step.quantile(0.75), alpha=0.2)
ax.axhline(0.9, ls="--", color="0.5", lw=1)
ax.set(xlabel="environment steps", ylabel="normalised reward per step",
       title=f"office world, RM {machine.name}")
ax.legend();"""),
    ("md", """Per seed: the final value and the first evaluation step at which the metric reaches
0.9; over seeds, the interquartile mean (IQM: the mean of the middle half) of the final values
and the median of the steps to 0.9, as in the report's tables (`rmjax sweep` adds bootstrap
confidence intervals)."""),
    ("code", """from scipy.stats import trim_mean

rows = []
for algo, df in results.items():
    final = df.sort_values("step").groupby("seed")[METRIC].last()
    reached = df[df[METRIC] >= 0.9].groupby("seed")["step"].min().reindex(final.index)
    med = reached.fillna(np.inf).median()
    rows.append({"algo": algo, "final median": final.median(),
                 "final IQM": trim_mean(final, 0.25),
                 "steps to 0.9 (median seed)": "never" if not np.isfinite(med) else int(med),
                 "seeds reaching": f"{reached.notna().sum()}/{len(final)}"})
pd.DataFrame(rows).set_index("algo")"""),
    ("md", """The table above comes from the run this notebook was saved with (its default
budget). For full experiments with many seeds, resumable result stores, reports and plots,
use `rmjax sweep experiments/office.toml` (see `docs/experiments.md`); `rmjax.results.load`
reads their results as one DataFrame."""),
]


def build() -> nbformat.NotebookNode:
    nb = new_notebook()
    nb.cells = [new_markdown_cell(src) if kind == "md" else new_code_cell(src)
                for kind, src in CELLS]
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3",
                                 "language": "python"}
    nb.metadata["language_info"] = {"name": "python"}
    return nb


def execute(nb: nbformat.NotebookNode, timeout: int = 900) -> nbformat.NotebookNode:
    """Run ``nb`` top to bottom in a fresh python3 kernel (in a temporary directory), in place;
    no timing metadata, so that rerunning changes only what the outputs say."""
    import tempfile

    import nbclient

    with tempfile.TemporaryDirectory() as tmp:
        nbclient.NotebookClient(nb, timeout=timeout, kernel_name="python3", record_timing=False,
                                resources={"metadata": {"path": tmp}}).execute()
    return nb


if __name__ == "__main__":
    import sys

    out = pathlib.Path(__file__).with_name("explore.ipynb")
    nb = build()
    if "--execute" in sys.argv[1:]:
        execute(nb)
    nbformat.write(nb, out)
    print(f"wrote {out}")
