"""``rmjax export RUN_DIR [--seed i] -o OUT [--json]``: one seed's actor as numpy arrays and a
numpy-only loader (see docs/eval.md, :mod:`rmjax.export`)."""

from __future__ import annotations

import json

import click

from rmjax.cli import cli


@cli.command("export")
@click.argument("run_dir", type=click.Path(file_okay=False))
@click.option("--seed", "seed_index", type=int, default=0, show_default=True,
              help="which of the run's seeds (0-based index)")
@click.option("-o", "--out", required=True, type=click.Path(),
              help="a directory (actor.npz, actor.json, load_actor.py), or a file ending in "
                   ".npz (the arrays and the spec alone)")
@click.option("--no-check", is_flag=True,
              help="skip comparing the exported actor with the JAX learner's greedy actions")
@click.option("--json", "as_json", is_flag=True, help="print the export's spec as JSON")
def export_command(run_dir, seed_index, out, no_check, as_json):
    """Export the actor of seed SEED of the run in RUN_DIR: its parameters, observation
    normaliser and architecture, loadable with numpy alone (load_actor.py). Supported: ddpg,
    td3, sac, ppo (greedy actions), dqn, ddqn, qlearning (greedy argmax); a conv torso
    (ViZDoom's frames) too."""
    import pathlib

    from rmjax import export, export_loader
    from rmjax.train.compile_cache import enable_compilation_cache
    from rmjax.train.greedy import load_stored_policy

    enable_compilation_cache()
    policy = load_stored_policy(run_dir, seed_index)  # a host task's too (ViZDoom)
    from rmjax.cli.outdir import output_errors

    with output_errors(out, "--out"):
        spec = export.export_policy(policy, out)
    target = pathlib.Path(out)
    npz = target if target.suffix.lower() == ".npz" else target / export_loader.NPZ_NAME
    check = None if no_check else export.check_export(policy, npz)
    if as_json:
        click.echo(json.dumps({"out": str(out), "spec": spec, "check": check}, indent=2))
        return
    net = spec.get("network")
    torso = "conv torso + " if net and any("torso" in op for op in net["trunk"]) else ""
    what = (f"Q-table {spec['table']['states']} x {spec['table']['actions']}" if net is None
            else f"{torso}{' x '.join(map(str, net['hidden'])) or 'no hidden layers'} "
                 f"{net['activation']}, output {net['output']}")
    files = ("" if target.suffix.lower() == ".npz"
             else f" ({export_loader.NPZ_NAME}, {export.ACTOR_JSON}, {export.LOADER_NAME})")
    click.echo(f"{spec['env']} {spec['algo']} {spec['learner']}, seed {seed_index}: {what}; "
               f"input obs[{spec['observation']['env_size']}] + RM state of "
               f"{spec['observation']['rm_states']} -> {out}{files}")
    if check is not None:
        if "max_abs_diff" in check:
            click.echo(f"check: numpy and JAX greedy actions differ by at most "
                       f"{check['max_abs_diff']:.2g} on {check['inputs']} inputs")
        else:
            click.echo(f"check: the JAX greedy action is a numpy greedy action on "
                       f"{100 * check['greedy_agreement']:.0f}% of {check['inputs']} inputs "
                       f"(the same action on {100 * check['same_action']:.0f}%; ties are "
                       "broken at random by JAX, to the first by numpy)")
