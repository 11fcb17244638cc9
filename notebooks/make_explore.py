"""Generate notebooks/explore.ipynb (no outputs): ``python notebooks/make_explore.py``."""

from __future__ import annotations

import pathlib

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

CELLS = [
    ("md", """# Exploring reward machines with rmjax

This notebook walks through the library end to end on the office world:

1. write a reward machine (RM) in the native `.rm` format and draw it;
2. wrap an environment with it (the RM product wrapper) and step through an optimal episode;
3. train tabular Q-learning briefly with CPB (cross-product baseline) and CRM
   (counterfactual experiences) on an office task, several seeds in one vmapped call;
4. plot the learning curves and compare the two.

Budgets are small so that it runs in a minute or two on a laptop CPU. Set the environment
variables `RMJAX_NOTEBOOK_STEPS` / `RMJAX_NOTEBOOK_SEEDS` to change them (the test suite
shrinks them to run the notebook headless)."""),
    ("code", """import os
import pathlib
import tempfile

import rmjax  # import first: exposes the CPU cores as JAX devices (seeds are sharded over them)
import jax
import numpy as np
import pandas as pd
import matplotlib.pyplot as plt

STEPS = int(os.environ.get("RMJAX_NOTEBOOK_STEPS", "40000"))  # environment steps per seed
SEEDS = int(os.environ.get("RMJAX_NOTEBOOK_SEEDS", "4"))
print(f"{STEPS:,} steps x {SEEDS} seeds per algorithm; devices: {jax.devices()}")"""),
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
rm_path = pathlib.Path(tempfile.mkdtemp()) / "deliver_mail.rm"
rm_path.write_text(RM_TEXT)

from rmjax import rm as rm_lib

machine = rm_lib.load(rm_path)
print(machine.name, "states:", machine.states, "terminal:", machine.terminal)
for edge in machine.edges:
    print(f"  {edge.source} -> {edge.target} : {edge.formula_text}  reward {edge.reward.to_text()}")
print("RS potentials (Phi = V, gamma_rs = 0.9):", rm_lib.potentials(machine, 0.9))"""),
    ("md", """Draw it (the same as `rmjax rm dot deliver_mail.rm -o rm.svg`). Without Graphviz's `dot`
program the DOT source is printed instead."""),
    ("code", """import shutil

import graphviz
from IPython.display import display

from rmjax.cli.rm_cmd import dot_source

source = dot_source(machine)
if shutil.which("dot"):
    display(graphviz.Source(source))
else:
    print(source)"""),
    ("md", """## 2. Wrap the office world with the RM

A *task* is a base environment plus a labelling function and a compiled RM. The product
wrapper (`RMProductEnv`) appends the one-hot RM state to the observation, pays the RM's reward,
and exposes what CRM needs (`info["crm"]`: the RM step from *every* RM state)."""),
    ("code", """from rmjax.envs import RMProductEnv, Task, register
from rmjax.envs import office
from rmjax.envs.grid import cell_label_fn

task = Task(name="office-deliver-mail", env=office.OfficeEnv(), prop_names=office.PROP_NAMES,
            label_fn=cell_label_fn(office.label_table()), feature_fn=lambda s, a, s2: {},
            rm=rm_lib.compile_rm(machine), episode_length=1000,
            description="office world: mail, then the office")
env = RMProductEnv(task)
register(task.name, lambda **kw: task, overwrite=True)  # now rmjax.envs.make(task.name) works
print("observation:", env.observation_size, "=", env.env_observation_size, "(grid) +",
      env.num_rm_states, "(RM one-hot); actions:", env.unwrapped.num_actions)"""),
    ("md", """The exact oracle (value iteration on the product MDP) gives a shortest successful
episode; step the wrapped environment along it and watch the RM state."""),
    ("code", """from rmjax.envs.grid_oracle import oracle_for_task

oracle = oracle_for_task(task)
actions = oracle.optimal_paths[0]
print(f"shortest episode: {len(actions)} steps; optimal reward per step {oracle.optimal_reward_per_step:.4f}")

step = jax.jit(env.step)
state = env.reset(jax.random.PRNGKey(0))
names = task.rm.state_names
trace = []
for t, a in enumerate(actions):
    u = int(state.info["rm_state"])
    state = step(state, jax.numpy.int32(a))
    tr = state.info["transition"]
    cell = office.cell_from_obs(tr["next_obs_env"])
    trace.append({"t": t + 1, "action": "urdl"[a], "xy": office.xy_of(int(cell)),
                  "rm": f"{names[u]} -> {names[int(tr['next_rm_state'])] if int(tr['next_rm_state']) < len(names) else 'terminal'}",
                  "reward": float(state.reward), "done": bool(state.done)})
pd.DataFrame(trace).query("reward != 0 or rm.str.split(' -> ').str[0] != rm.str.split(' -> ').str[1]")"""),
    ("md", """## 3. Train CPB and CRM on an office task

`rmjax.train.run.train` runs all seeds of one configuration in one vmapped call (sharded over
the devices). Configurations start from the task's defaults (SPEC 2.3: Q-learning, lr 0.5,
epsilon 0.1, optimistic init 2.0, gamma 0.9) and are validated by `resolve_config`. We use
office task 3 (mail and coffee in any order, then the office), whose curves are normalised by
the oracle."""),
    ("code", """import time

from rmjax.train.config import merge, resolve_config
from rmjax.train.defaults import task_defaults
from rmjax.train.run import train

ENV = "office-t3"
results = {}
for algo in ("cpb", "crm"):
    config = resolve_config(merge(task_defaults(ENV), {
        "env": ENV, "algo": algo, "seeds": SEEDS, "steps": STEPS,
        "eval_points": 20, "stats_window": 100}))
    t0 = time.perf_counter()
    result = train(config)
    results[algo] = pd.DataFrame(result.rows)
    print(f"{algo}: {time.perf_counter() - t0:.1f} s, final normalised reward per step "
          f"(median over seeds) {result.summary['normalized_reward_per_step']['median']:.3f}")
results["crm"].tail(SEEDS)"""),
    ("md", """## 4. Learning curves and comparison

The running average of reward per step of the epsilon-greedy training episodes, divided by the
expected reward per step of the optimal policy with the same epsilon; mean over seeds with the
25th-75th percentile band (what `rmjax sweep` plots)."""),
    ("code", """from rmjax.report.plots import curve_stats

fig, ax = plt.subplots(figsize=(6.4, 4))
for algo, df in results.items():
    steps, mean, q25, q75 = curve_stats(df, "normalized_reward_per_step")
    ax.plot(steps, mean, label=algo)
    ax.fill_between(steps, q25, q75, alpha=0.2)
ax.axhline(0.9, ls="--", color="0.5", lw=1)
ax.set(xlabel="environment steps", ylabel="normalised reward per step", title=ENV)
ax.legend();"""),
    ("code", """from rmjax.report.plots import interval_estimates
from rmjax.report.markdown import final_values, steps_to_threshold

scores = {algo: final_values(df, "normalized_reward_per_step") for algo, df in results.items()}
estimates, method = interval_estimates({k: v[:, None] for k, v in scores.items()}, reps=500)
rows = []
for algo, df in results.items():
    med, reached, n = steps_to_threshold(df, "normalized_reward_per_step", 0.9)
    iqm, lo, hi = estimates[algo]
    rows.append({"algo": algo, "final median": np.median(scores[algo]), "IQM": iqm,
                 "95% CI": f"[{lo:.3f}, {hi:.3f}]",
                 "steps to 0.9": "never" if not np.isfinite(med) else int(med),
                 "seeds reaching": f"{reached}/{n}"})
print(method)
pd.DataFrame(rows).set_index("algo")"""),
    ("md", """With 40k steps per seed CRM typically reaches 0.9 of the epsilon-optimal reward per step
in about 27k steps while CPB is still far from it (SPEC 2.3: CPB needs about 70k). For full
experiments with many seeds, resumable result stores, reports and plots, use
`rmjax sweep experiments/office.toml` (see `docs/experiments.md`)."""),
]


def build() -> nbformat.NotebookNode:
    nb = new_notebook()
    nb.cells = [new_markdown_cell(src) if kind == "md" else new_code_cell(src)
                for kind, src in CELLS]
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3",
                                 "language": "python"}
    nb.metadata["language_info"] = {"name": "python"}
    return nb


if __name__ == "__main__":
    out = pathlib.Path(__file__).with_name("explore.ipynb")
    nbformat.write(build(), out)
    print(f"wrote {out}")
