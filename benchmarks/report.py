"""Reports from the benchmark results: ``summary.md``, ``docs/performance.md``, README section.

    .venv/bin/python benchmarks/report.py [--results DIR] [--docs]

Reads every ``<results>/<name>.json`` that ``run_all.py`` (or a single ``bench_*.py``) wrote
and renders markdown tables; missing benchmarks are left out. ``write_reports`` writes
``<results>/summary.md`` and, with ``docs=True``, ``docs/performance.md`` and the text between
``<!-- performance:start -->`` and ``<!-- performance:end -->`` in ``README.md`` (markers
appended at the end when absent; nothing else in the README changes).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import common  # noqa: E402

README = common.ROOT / "README.md"
PERFORMANCE_DOC = common.ROOT / "docs" / "performance.md"
START, END = "<!-- performance:start -->", "<!-- performance:end -->"
NAMES = ("training", "seed_scaling", "cheetah", "breakdown", "crm_scaling", "learner", "compile", "physics",
         "sample_efficiency", "peer", "checkpoint", "doom_pool",
         "env_throughput")


# -- loading and formatting ---------------------------------------------------------------------
def load(results: pathlib.Path) -> dict[str, dict]:
    out = {}
    for name in (*NAMES, "run_all"):
        path = results / f"{name}.json"
        if path.is_file():
            out[name] = json.loads(path.read_text())
    return out


def num(x, digits: int = 3) -> str:
    """A number with ``digits`` significant figures (thousands separated), or a dash."""
    if x is None:
        return "–"
    x = float(x)
    if x == 0:
        return "0"
    if abs(x) >= 10 ** (digits - 1):
        return f"{x:,.0f}"
    return f"{x:.{digits}g}"


def spread(r: dict | None) -> str:
    """``median (min–max)`` of a rate or timing dict."""
    if not r:
        return "–"
    return f"{num(r['median'])} ({num(r['min'])}–{num(r['max'])})"


def size(n: float | None) -> str:
    if n is None:
        return "–"
    for unit in ("B", "KiB", "MiB", "GiB"):
        if abs(n) < 1024 or unit == "GiB":
            return f"{num(n)} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return str(n)


def table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def median_of(rec: dict, key: str):
    v = rec["metrics"].get(key)
    return v["median"] if isinstance(v, dict) else v


def provenance(doc: dict) -> str:
    recs = doc.get("records") or [{}]
    mach = recs[-1].get("machine", {})  # a --merge run's own records come last
    earlier = "".join(f"; the other cases from `{m.get('command', '?')}` ({m.get('mode')}), "
                      f"{m.get('date', '?')}" for m in doc.get("merged_from", []))
    return (f"_{doc['benchmark']}: `{doc.get('command', '?')}` ({doc.get('mode')}), "
            f"{doc.get('date', '?')}, {num(doc.get('wall_time_s'))} s; "
            f"commit {str(mach.get('git_commit'))[:10]}{earlier}_")


# -- sections -------------------------------------------------------------------------------------
def training_section(doc: dict) -> str:
    rows = []
    for r in doc["records"]:
        p, m = r["params"], r["metrics"]
        learner = p.get("learner", "–") + (
            f" ({p['matmul_dtype']})" if p.get("matmul_dtype", "float32") != "float32" else "")
        rows.append([p["env"], p["algo"].upper(), learner, p["seeds"],
                     f"{p['devices_used']} of {p['devices_available']}",
                     spread(m["env_steps_per_s"]), num(m["env_steps_per_s_per_seed"]["median"]),
                     spread(m["updates_per_s"]), p.get("batch_rows") or "–",
                     num(m["compile_s"])])
    out = [table(["task", "algo", "learner", "seeds", "devices used / exposed", "env steps/s",
                  "per seed", "updates/s", "batch rows", "compile s"], rows)]
    ratios = crm_cpb_ratios(doc)
    if ratios:
        out.append("CRM / CPB environment steps/s (same task, seeds, devices): "
                   + "; ".join(f"{k} {v:.2f}" for k, v in ratios.items()) + ".")
    return "\n\n".join(out)


def crm_cpb_ratios(doc: dict) -> dict[str, float]:
    by = {}
    for r in doc["records"]:
        p = r["params"]
        if (not p.get("task_learner", True)  # extra learners have CRM cases only
                or p.get("matmul_dtype", "float32") != "float32"):
            continue
        by[(p["env"], p["seeds"], p["devices_available"], p["algo"])] = median_of(
            r, "env_steps_per_s")
    out = {}
    for (env, seeds, dev, algo), v in sorted(by.items()):
        if algo == "crm" and (env, seeds, dev, "cpb") in by:
            out[f"{env} x{seeds} seeds/{dev} dev"] = v / by[(env, seeds, dev, "cpb")]
    return out


def scaling_section(doc: dict) -> str:
    base = {}
    for r in doc["records"]:
        if r["params"]["timed"]:
            key = r["params"]["replay_mode"]
            base.setdefault(key, (r["params"]["rm_states"], median_of(r, "env_steps_per_s")))
    rows = []
    for r in sorted(doc["records"], key=lambda r: (r["params"]["replay_mode"],
                                                   r["params"]["rm_states"])):
        p, m = r["params"], r["metrics"]
        timed = p["timed"]
        rel = "–"
        if timed and p["replay_mode"] in base:
            u0, v0 = base[p["replay_mode"]]
            rel = f"{median_of(r, 'env_steps_per_s') / v0:.2f} (vs U={u0})"
        rows.append([p["rm_states"], p["laps"], p["replay_mode"],
                     size(m["replay_bytes_per_env_step"]), size(m["replay_total_bytes"]),
                     spread(m.get("env_steps_per_s")) if timed else "not timed", rel,
                     num(m.get("compile_s")) if timed else "–"])
    note = doc.get("notes", {})
    return (table(["RM states U", "laps k", "replay", "bytes / env step",
                   "replay total", "env steps/s", "relative", "compile s"], rows)
            + f"\n\nBatch: {note.get('batch', '?')}; replay: {note.get('replay', '?')}.")


def learner_rows(doc: dict) -> list[dict]:
    """One entry per (layout, batch rows, matmul dtype): rates and the fraction of the float32
    peak; in the process-per-core layout the cores' rates and peaks are summed."""
    groups: dict[tuple, list[dict]] = {}
    for r in doc["records"]:
        if r["params"]["kind"] == "ddpg update":
            p = r["params"]
            key = (p.get("layout", "one process"), p["batch_rows"],
                   p.get("matmul_dtype", "float32"))
            groups.setdefault(key, []).append(r)
    out = []
    for (layout, batch, dtype), recs in groups.items():
        ms = [r["metrics"] for r in recs]
        updates = sum(m["updates_per_s"]["median"] for m in ms)
        flops = sum(m["flops_per_s"]["median"] for m in ms)
        peak = sum(m["peak_flops_per_s"] for m in ms)
        f32_updates = sum(r["metrics"]["updates_per_s"]["median"]
                          for r in groups.get((layout, batch, "float32"), [])) or None
        out.append({"layout": layout, "processes": len(recs), "batch": batch, "dtype": dtype,
                    "updates_per_s": updates, "spread": ms[0]["updates_per_s"] if len(ms) == 1
                    else None, "speedup": updates / f32_updates if f32_updates else None,
                    "mflop": ms[0]["flops_per_update"] / 1e6, "flops": flops, "peak": peak,
                    "fraction": flops / peak,
                    "layer": sum(m["layer_matmul_flops_per_s"]["median"] for m in ms)})
    return out


def learner_section(doc: dict) -> str:
    rows = [[e["layout"], e["processes"], e["batch"], e["dtype"],
             spread(e["spread"]) if e["spread"] else num(e["updates_per_s"]),
             num(e["speedup"]) if e["speedup"] else "–", num(e["mflop"]),
             num(e["flops"] / 1e9), num(e["peak"] / 1e9), f"{100 * e['fraction']:.0f}%",
             num(e["layer"] / 1e9), f"{100 * e['flops'] / e['layer']:.0f}%"]
            for e in learner_rows(doc)]
    peak = [r for r in doc["records"] if r["params"]["kind"] == "peak matmul"]
    peaks = ", ".join(f"{p['params'].get('layout', 'one process')}"
                      f"{' core ' + str(p['params']['core']) if 'core' in p['params'] else ''} "
                      f"{p['metrics']['shape'][0][0]}² {p['params'].get('when', '')} "
                      f"{num(p['metrics']['flops_per_s']['median'] / 1e9)}" for p in peak)
    return (table(["layout", "processes", "batch rows", "matmuls", "updates/s (total)",
                   "x float32", "MFLOP / update", "GFLOP/s (total)", "float32 peak GFLOP/s",
                   "of float32 peak", "layer matmul GFLOP/s", "of layer matmul"], rows)
            + "\n\nLayouts: `one process`: one process on every core (XLA's intra-op threads); "
            "`process per core`: one pinned process per core, all at once (the layout "
            "`rmjax train` gives seeds), rates and peaks summed over the cores. Peak: the best "
            "square float32 matmul measured by the same process(es) before and after. Float32 "
            f"matmul GFLOP/s measured: {peaks}. bfloat16 rows count float32-equivalent FLOPs "
            "(the same matmuls).")


def median_value(values):
    """The median of ``values`` (None when empty), as statistics.median."""
    import statistics

    return statistics.median(values) if values else None


def seed_scaling_section(doc: dict) -> str:
    rows, by_case = [], {}
    for r in doc["records"]:
        p, m = r["params"], r["metrics"]
        by_case.setdefault((p.get("layout", "processes"), p["seeds"], p["matmul_dtype"]),
                           []).append(m)
    one = {dtype: [m.get("env_steps_per_s") for m in ms if m.get("env_steps_per_s")]
           for (layout, seeds, dtype), ms in by_case.items()
           if seeds == 1 and layout == "processes"}
    for (layout, seeds, dtype), ms in sorted(by_case.items(),
                                             key=lambda kv: (kv[0][0], kv[0][2], kv[0][1])):
        med = median_value([m["env_steps_per_s"] for m in ms if m.get("env_steps_per_s")])
        base = median_value(one.get(dtype))
        finished = sum(m["outcome"] == "finished" for m in ms)
        rows.append([layout, seeds, dtype, ms[0].get("processes"), ms[0].get("padding_seeds"),
                     num(med), num(med / seeds) if med else "–",
                     num(med / base) if med and base else "–",
                     f"{finished} / {len(ms)}", sum(m["restarts"] for m in ms),
                     num(max(m["wall_s"] for m in ms))])
    return (table(["layout", "seeds", "matmuls", "processes", "padding seeds",
                   "env steps/s (total)",
                   "per seed", "x 1 seed", "runs finished", "watchdog restarts",
                   "slowest run s"], rows)
            + "\n\nSwimmer CRM, Baselines schedule (100 steps + 50 updates of U x 64 = 256 rows), "
            "no evaluation. `processes`: seeds spread over one single-device process per core "
            "(`rmjax.train.processes`, what the CLI does); `inline`: one process, the seed "
            "axis shard_mapped over its CPU devices. Rates are between the first and the last "
            "chunk (the first includes compilation); several runs of a case: the median; "
            "x 1 seed is against the median 1-seed run in the process layout.")


def compile_section(doc: dict) -> str:
    rows = []
    for r in doc["records"]:
        p, m = r["params"], r["metrics"]
        rows.append([p["env"], p["cache"], num(m["init_first_call_s"]), num(m["chunk_trace_s"]),
                     num(m["chunk_compile_s"]), num(m["time_to_first_chunk_s"])])
    return table(["task", "cache", "init (1st call) s", "chunk trace s", "chunk compile s",
                  "to first chunk s"], rows)


def checkpoint_section(doc: dict) -> str:
    rows = []
    for r in doc["records"]:
        p, m = r["params"], r["metrics"]
        rows.append([p["env"], p["seeds"], size(p["carry_bytes"]), p["how"], spread(m["seconds"]),
                     size(m["written_bytes"]) if p["how"] != "restore" else "–",
                     f"{100 * m['written_fraction']:.1f}%" if p["how"] != "restore" else "–"])
    note = ("\n\nCRM, the task's replay capacity (1e6 real transitions per seed), buffers full; "
            "one chunk = one evaluation point's new rows per seed. `single file`: the earlier "
            "format, the whole carry rewritten per chunk; `blocks`: content-addressed blocks of "
            f"{size(doc.get('notes', {}).get('block_bytes'))}, only changed blocks written "
            "(`rmjax/store/checkpoint.py`). Times include fsync.")
    return table(["task", "seeds", "carry", "save", "seconds", "written", "of carry"],
                 rows) + note


def doom_pool_section(doc: dict) -> str:
    if not doc["records"]:
        return f"Not measured: {doc.get('notes', {}).get('skipped', 'no records')}."
    rows = []
    for r in doc["records"]:
        p, m = r["params"], r["metrics"]
        eff = m.get("per_core_efficiency")
        rows.append([r["case"], p.get("workers", "–"), p.get("num_envs", 1),
                     spread(m["env_steps_per_s"]), f"{100 * eff:.0f}%" if eff is not None else "–"])
    return table(["case", "workers", "envs", "env steps/s", "of single rate per core used"],
                 rows) + ("\n\nViZDoom basic, random actions, grey 80 x 60, frame skip 4, 4 "
                          "stacked frames, game-variable labels. Goal: a pool reaches at least "
                          "80% of the single-game rate per core it uses. `train-ddqn-*`: the "
                          "whole host training loop (`rmjax train doom-basic --learner ddqn`, "
                          "its 4 games, the epsilon-greedy DDQN acting, RM/CRM side, replay and "
                          "one update of 32 rows (x U under CRM) per 4 env steps), the median "
                          "chunk after the first.")


def physics_section(doc: dict) -> str:
    rows = []
    for r in doc["records"]:
        p, m = r["params"], r["metrics"]
        dev = f"{p['devices_used']} of {p['devices_available']}" if "devices_used" in p else "–"
        rows.append([p.get("engine", r["case"]), p.get("num_envs", "–"), p.get("threads", "–"),
                     dev, spread(m["env_steps_per_s"]),
                     f"{m['speedup_vs_mujoco_c']:.2f}" if "speedup_vs_mujoco_c" in m else "1",
                     f"{m['speedup_vs_mujoco_rollout']:.2f}"
                     if "speedup_vs_mujoco_rollout" in m else "–"])
    source = doc["records"][0]["params"].get("source", "?") if doc["records"] else "?"
    return (table(["engine", "envs", "C threads", "JAX devices", "env steps/s",
                   "x C loop", "x C rollout (same envs)"], rows)
            + f"\n\nOne env step = 4 physics steps (frame skip). MJX rows step the product env "
              f"(swimmer + RM) as the training loop does. Measuring functions: {source}.")


def env_throughput_section(doc: dict) -> str:
    """The MJX engineer's own benchmark (``env_throughput.py``), when its JSON is present."""
    rows = []
    for r in doc["records"]:
        p, m = r["params"], r["metrics"]
        rows.append([p.get("env", "–"), p.get("engine", "–"), p.get("batch", "–"),
                     p.get("threads", "–"),
                     f"{m.get('devices_used', '–')} of {p.get('process_devices', '–')}"
                     if "process_devices" in p else "–",
                     p.get("partition", "–"), spread(m.get("env_steps_per_s"))])
    return table(["env", "engine", "batch", "C threads", "JAX devices", "partition",
                  "env steps/s"], rows)


def sample_section(doc: dict) -> str:
    rows = []
    for r in doc["records"]:
        p, m = r["params"], r["metrics"]
        for name, v in m.items():
            if not isinstance(v, dict) or "median_steps" not in v:
                continue
            med = num(v["median_steps"]) if v["median_steps"] is not None \
                else f"> {num(p['steps'])}"
            rows.append([p["env"], p["algo"].upper(), name, med,
                         f"{v['reached']} / {v['seeds']}", num(p["steps"])])
    finals = []
    for r in doc["records"]:
        f = r["metrics"].get("final", {})
        finals.append(f"{r['params']['env']} {r['params']['algo'].upper()}: "
                      + ", ".join(f"{k} {num(v)}" for k, v in f.items()))
    return (table(["task", "algo", "milestone", "median steps", "seeds reached", "budget"], rows)
            + "\n\nFinal point (median over seeds): " + "; ".join(finals) + ".")


CHEETAH_GOAL = 1500  # issue 9: cheetah-rm1, 4 seeds, env steps/s in total on the 2 cores


def cheetah_section(doc: dict) -> str:
    rows = []
    for r in sorted(doc["records"], key=lambda r: (r["params"].get("layout", "processes"),
                                                   r["params"]["matmul_dtype"] != "float32",
                                                   r["params"]["algo"])):
        p, m = r["params"], r["metrics"]
        rate = m.get("env_steps_per_s")
        chunks = m.get("chunk_s") or []
        rows.append([p.get("layout", "processes"), p["algo"].upper(), p["matmul_dtype"],
                     p["seeds"], m.get("processes"), m.get("batch_size"), num(rate),
                     f"{num(min(chunks))}–{num(max(chunks))}" if chunks else "–",
                     ("yes" if rate >= CHEETAH_GOAL else "no") if rate else "–",
                     m["outcome"]])
    return (table(["layout", "algo", "matmuls", "seeds", "processes",
                   "batch (rows per RM state)", "env steps/s (total)", "chunk s (min–max)",
                   f">= {CHEETAH_GOAL}", "outcome"], rows)
            + "\n\ncheetah-rm1, the whole training loop as `rmjax train cheetah-rm1 --seeds 4` "
            "runs it (`processes`: one single-device process per core, 2 seeds each; `inline`: "
            "`--processes inline` with two CPU devices, the seed axis shard_mapped over them), "
            "the task's defaults "
            "(DDPG 2 x 256, batch 100, Baselines schedule: 100 env steps + 50 updates per "
            "iteration; CRM batches 2 x 100 rows), no evaluation. The rate is between the first "
            "and the last chunk of 1,000 steps per seed; this machine's speed varies by up to "
            "1.3x between runs minutes apart, so read a single row with that in mind.")


def breakdown_section(doc: dict) -> str:
    parts = ["iteration", "collect", "physics", "rm_rows_replay_acting", "noise", "updates"]
    labels = {"iteration": "whole iteration", "collect": "collect (no updates, no noise)",
              "physics": "  of which physics", "rm_rows_replay_acting":
              "  of which RM, CRM rows, replay add, acting", "noise":
              "parameter noise (perturbed acting, redraws)",
              "updates": "50 updates (sampling, noise adaptation included)"}
    records = sorted(doc["records"], key=lambda r: (r["params"].get("env", "swimmer-circle")
                                                    != "swimmer-circle",
                                                    r["params"].get("env", ""),
                                                    r["params"].get("algo", ""),
                                                    r["params"]["seeds"]))
    rows = []
    for part in parts:
        row = [labels[part]]
        for r in records:
            m = r["metrics"]
            row += [f"{1e3 * m['seconds_per_env_step'][part]:.3f}",
                    f"{100 * m['share_of_iteration'][part]:.0f}%"]
        rows.append(row)
    def label(r):
        p = r["params"]
        return (f"{p.get('env', 'swimmer-circle')} {p.get('algo', 'crm').upper()}, "
                f"{p['seeds']} seed(s)")

    header = ["part (per env step of all seeds)"]
    for r in records:
        header += [f"ms, {label(r)}", "share"]
    extra = "; ".join(
        f"{label(r)}: one evaluation call ({r['metrics']['eval_episodes']} "
        f"greedy episodes) {num(r['metrics']['evaluation_call_s'])} s, host work per chunk "
        f"(checkpoint + metrics) {num(r['metrics']['host_per_chunk_s'])} s" for r in records)
    return table(header, rows) + f"\n\nPer evaluation point / chunk: {extra}."


def peer_section(doc: dict) -> str:
    """rmjax against Stable-Baselines3 DDPG at equal work (``bench_peer.py``)."""
    ratios = doc.get("notes", {}).get("ratio_rmjax_over_sb3") or {}
    rows, install = [], None
    for r in doc["records"]:
        p, m = r["params"], r["metrics"]
        install = install or p.get("install")
        if p["library"] == "rmjax":
            how = (f"{m.get('processes', '–')} processes (CLI layout), "
                   f"{p['replay_mode']} replay, {p.get('matmul_dtype', 'float32')} matmuls")
            vs = "–"
        else:
            how = f"torch threads {m.get('torch_num_threads', p.get('torch_threads'))}"
            if p.get("torch_threads") == "default" and "torch_num_threads" in m:
                how += " (default)"
            v = ratios.get(str(p.get("torch_threads")))
            vs = f"{v['aggregate']:.2f} (per seed {v['per_seed']:.2f})" if v else "–"
        if m.get("skipped"):
            rows.append([p["library"], p["physics"], how, p["seeds"], p["batch_rows"],
                         f"skipped: {m['reason'][:120]}", "–", "–", "–"])
            continue
        rows.append([p["library"], p["physics"], how, p["seeds"], p["batch_rows"],
                     spread(m.get("env_steps_per_s")),
                     num((m.get("env_steps_per_s_per_seed") or {}).get("median")),
                     spread(m.get("updates_per_s")), vs])
    out = [table(["library", "physics", "how", "seeds", "batch rows", "env steps/s (total)",
                  "per seed", "updates/s", "rmjax / this"], rows)]
    if ratios:
        out.append("rmjax / SB3 env steps/s, all seeds (goal >= 5 x): " + "; ".join(
            f"against SB3 with torch threads {k}: {v['aggregate']:.2f} x "
            f"({'met' if v['goal_met'] else 'not met'}), per seed {v['per_seed']:.2f} x"
            + (f", per core {v['per_core']:.2f} x ({v['cores']['rmjax']} against "
               f"{v['cores']['sb3']})" if "per_core" in v else "")
            for k, v in ratios.items()) + ".")
    ratios_bf16 = doc.get("notes", {}).get("ratio_rmjax_bfloat16_over_sb3") or {}
    if ratios_bf16:
        out.append("With bfloat16 matmuls (the same work in reduced precision; the goal is "
                   "judged on float32): " + "; ".join(
                       f"against SB3 with torch threads {k}: {v['aggregate']:.2f} x"
                       for k, v in ratios_bf16.items()) + ".")
    text = ("Swimmer circling task, DDPG 2 x 256, batches of 64 rows, 100 env steps + 50 "
            "gradient steps per iteration, no evaluation. SB3: native MuJoCo with the reward "
            "machine written as a Gymnasium env (`benchmarks/peer_swimmer_env.py`), one seed, "
            "timed after its first training phase; rmjax: `swimmer-circle --algo crm` with "
            "`scale_with_rm_states=false`, 5 seeds, between the first and last chunk. Median "
            "of the runs. SB3's torch on several threads slows down badly when other work "
            "loads the cores.")
    if install:
        size_mib = (install.get("venv_bytes") or 0) / 2**20
        text += (f" Peer venv: {install['status']}"
                 + (f" in {num(install['install_s'])} s" if install["status"] == "installed"
                    else "") + (f", {num(size_mib)} MiB" if size_mib else "") + ".")
    skipped = doc.get("notes", {}).get("peer_skipped")
    if skipped:
        text += f" Peer skipped: {skipped[:300]}."
    out.append(text)
    return "\n\n".join(out)


SECTIONS = {
    "training": ("Whole training loop", training_section),
    "crm_scaling": ("CRM cost against the number of RM states (swimmer, CRM, 1 seed)",
                    scaling_section),
    "seed_scaling": ("Seeds over processes: swimmer CRM scaling and repeated multi-seed runs",
                     seed_scaling_section),
    "cheetah": ("Half-cheetah whole loop: cheetah-rm1, 4 seeds over the cores", cheetah_section),
    "breakdown": ("Where a DDPG iteration's time goes (one process on one core)",
                  breakdown_section),
    "learner": ("Learner: DDPG updates (2 x 256, swimmer shapes)", learner_section),
    "compile": ("Compile time of the training chunk", compile_section),
    "physics": ("Physics: MJX swimmer against MuJoCo C", physics_section),
    "env_throughput": ("Environment throughput (benchmarks/env_throughput.py)",
                       env_throughput_section),
    "sample_efficiency": ("Sample efficiency: CPB against CRM", sample_section),
    "peer": ("Against a peer: Stable-Baselines3 DDPG at equal work (swimmer)", peer_section),
    "checkpoint": ("Checkpoint cost per chunk (full replay buffers)", checkpoint_section),
    "doom_pool": ("ViZDoom host-environment pool against one game", doom_pool_section),
}


def machine_line(docs: dict) -> str:
    for name in NAMES:
        if name in docs and docs[name].get("records"):
            m = docs[name]["records"][0]["machine"]
            v = m.get("versions", {})
            return (f"{m.get('cpu_model')}, {m.get('cpu_count')} cores, Python {m.get('python')}, "
                    f"jax {v.get('jax')}, mujoco-mjx {v.get('mujoco-mjx')}, "
                    f"commit {str(m.get('git_commit'))[:10]}")
    return "unknown"


def time_split(docs: dict) -> list[str]:
    """Swimmer, 1 seed: the loop's time per env step against physics and learner alone."""
    if not {"training", "physics", "learner"} <= set(docs):
        return []
    mjx = [r for r in docs["physics"]["records"] if r["params"].get("engine") == "mjx"
           and r["params"].get("num_envs") == 1]
    learner = {r["params"]["batch_rows"]: median_of(r, "updates_per_s")
               for r in docs["learner"]["records"] if r["params"]["kind"] == "ddpg update"
               and r["params"].get("matmul_dtype", "float32") == "float32"
               and r["params"].get("layout", "one process") == "one process"}
    if not mjx:
        return []
    physics_s = 1.0 / median_of(mjx[0], "env_steps_per_s")
    out = []
    for r in docs["training"]["records"]:
        p = r["params"]
        if (p["env"] != "swimmer-circle" or p["seeds"] != 1 or p.get("batch_rows") not in learner
                or not p.get("task_learner", True)):  # the learner benchmark times DDPG
            continue
        loop_s = 1.0 / median_of(r, "env_steps_per_s")
        learn_s = p["updates_per_iteration"] / p["steps_per_iteration"] / learner[p["batch_rows"]]
        out.append(f"{p['algo'].upper()} ({p['devices_available']}-device process): "
                   f"{1e3 * loop_s:.2f} ms per env step = physics {1e3 * physics_s:.2f} ms "
                   f"({100 * physics_s / loop_s:.0f}%) + learner {1e3 * learn_s:.2f} ms "
                   f"({100 * learn_s / loop_s:.0f}%, {p['updates_per_iteration']} updates of "
                   f"{p['batch_rows']} rows per {p['steps_per_iteration']} steps) + the rest "
                   f"(RM, replay, acting) {1e3 * max(loop_s - physics_s - learn_s, 0):.2f} ms")
    return out


def summary_markdown(docs: dict) -> str:
    parts = ["# Benchmark results", "", f"Machine: {machine_line(docs)}."]
    run = docs.get("run_all")
    if run:
        parts.append(f"Last `run_all`: `{run['command']}` ({run['mode']}), {run['date']}, "
                     f"{num(run['wall_time_s'])} s wall, {num(run.get('cpu_time_s'))} s CPU"
                     + (f"; failed: {', '.join(run['failed'])}" if run["failed"] else "") + ".")
    for name, (title, fn) in SECTIONS.items():
        if name in docs:
            parts += ["", f"## {title}", "", fn(docs[name]), "", provenance(docs[name])]
    if run:
        parts += ["", "## Run time of each benchmark", "",
                  table(["benchmark", "wall s", "CPU s", "status"],
                        [[b["benchmark"], num(b["wall_time_s"]), num(b.get("cpu_time_s")),
                          "ok" if b["returncode"] == 0 else f"failed ({b['returncode']})"]
                         for b in run["benchmarks"]])]
    split = time_split(docs)
    if split:
        parts += ["", "## Where the swimmer loop's time goes (1 seed)", "",
                  "From the benchmarks above, each part measured alone (so only roughly "
                  "additive):", ""] + [f"- {line}" for line in split]
    return "\n".join(parts) + "\n"


# -- docs/performance.md and the README section ----------------------------------------------------
DOC_INTRO = """# Performance

Generated by `benchmarks/report.py` from `benchmarks/results/*.json` (written by
`make bench` / `make bench-quick`, i.e. `benchmarks/run_all.py [--quick]`); do not edit by
hand. What each benchmark measures and how is described in `benchmarks/README.md`.

Method: every timing is the median of repeated calls of an already compiled function, shown
as `median (min–max)`; rates are work / time, so the minimum rate comes from the slowest call.
Compilation is excluded from rates and reported on its own (a "compile s" of a fraction of a
second is a load from the persistent cache). `--quick` results are a smoke run (one seed, few
repeats, tiny budgets). The reference machine is a 2-core CPU, often shared: expect tens of
percent of noise between runs, more between the benchmarks of one run.

How to read the tables:
- Swimmer CRM trains on a batch of `U * 64` rows (the original code's scaling, U = 4), CPB on
  64, with 50 updates per 100 steps, so on a CPU the CRM/CPB steps/s ratio is mostly the
  learner's cost of 256 against 64 rows; the physics is the same.
- Office is tabular: an "update" is one online Q-learning step (U rows under CRM).
- The CRM scaling table keeps the batch at 64 rows, so it isolates what CRM itself costs as
  the RM grows (RM step over all states, counterfactual rows, replay writes and sampling, the
  wider one-hot input); with the original scaling the learner's work also grows as `U`.
- `ground` replay stores one transition per step whatever U; `rows` stores U rows per step.

Layout of the seeds. Multi-seed runs used to hang at random under jaxlib 0.10.2 (8-seed
swimmer runs on two CPU devices: 3 of 3, every XLA thread asleep). Native stacks of a hung
process showed both threads of XLA's intra-op pool inside LAPACK QR custom calls
(`lapack_sgeqrf_ffi` / `lapack_sorgqr_ffi` from flax's orthogonal initialiser, batched by
`vmap`), each waiting in `ParallelBatchMap` for work queued on the same, now full, pool. rmjax
now initialises orthogonal kernels without LAPACK (`rmjax.agents.networks.orthogonal`). The
CLI spreads the seeds over one single-device process per core (`rmjax/train/processes.py`,
with a watchdog); the seed-scaling table measures that layout, with repeated 5- and 8-seed
runs, and the in-process alternative (two devices, `--processes inline`). The "whole training
loop" table measures one process (the chunk alone).

Where the time goes. The breakdown table ablates the swimmer CRM chunk: on a CPU the 50
DDPG updates of 256 rows per 100 steps dominate, so seeds scale with the learner's FLOP
rate, not with the physics; `ddpg.matmul_dtype = "bfloat16"` is the lever for that part.

What limits the learner on this CPU (jaxlib 0.10.2; microbenchmarks on one pinned core,
`taskset -c 1 python benchmarks/probe_xla_cpu.py`, which writes
`benchmarks/results/xla_cpu_probe.json`):
- One seed's DDPG update at 256 rows takes 3.7-5.8 ms on one pinned core (60-95 GFLOP/s,
  against 115-140 for a 256³ float32 matmul there; the range is between runs and cores of
  the shared machine); in one unpinned process XLA's intra-op threads make it slower, not
  faster (the "one process" rows). Vmapping 4 seeds costs about 4 times one seed (3.8-6.6 ms
  per seed-update; `lax.map` 3.3-5.7): the work is linear in the seeds, so seeds scale with
  cores, not with batching.
- bfloat16: XLA CPU's bfloat16 kernel (YNNPACK) takes plain row-major products
  (`[M, K] @ [K, N]`; 180-320 GFLOP/s at 256³ on one core). XLA folds a transpose that
  feeds a dot into the dot's dimension numbers, so both backward products arrive with a
  transposed operand: the weight gradient `x^T g` contracts the batch axis of both operands,
  the input gradient `g W^T` the last axis of both. Inside the update YNNPACK took neither in
  bfloat16, and XLA upcast them to float32 dots (the optimised HLO: convert to float32
  before a float32 dot), so until 2026-12-18 bfloat16 sped an update by only 1.1-1.3x.
  Optimization barriers (expanded before the folding pass), a runtime multiply and XLA's
  XNNPACK / oneDNN / YNNPACK dot flags did not stop it; jax/jaxlib 0.12.0.1 does the same.
  - What does: padding the transposed operand by one row and slicing the row off again
    (`rmjax.agents.networks.materialised_transpose`). The dot then gets a plain row-major
    operand and every 256-wide product of the DDPG update is a bfloat16 YNNPACK fusion
    (only the output layers' 2- and 1-wide products stay float32). The numbers do not change:
    the custom VJP already rounded the cotangent and the operands to bfloat16, and the upcast
    dots multiplied those same values exactly in float32; only the summation order differs.
  - The copies cost: a bfloat16 transpose of 256 x 256 takes about 75 us on one core (a
    float32 one about 20 us), a quarter of a bfloat16 256³ product. Transposing in float32
    and converting afterwards lets XLA move the convert and leaves a bfloat16 dot that
    neither YNNPACK nor XLA's fallback runs ("Unsupported element type for DotThunk"), so the
    transpose stays in bfloat16.
  - Net, on one pinned core (`probe_xla_cpu.py`, 2026-12-18 20:35 UTC): the materialised
    weight-gradient form runs at 123 GFLOP/s against 91 for the upcast one (the copy
    included), and the swimmer-shaped DDPG update at 256 rows takes 2.40 ms in bfloat16
    against 3.75 ms in float32 (1.56x; 4 vmapped seeds 2.69 against 3.66 ms per
    seed-update). In the learner table above bfloat16 at 256 rows exceeds the float32
    matmul peak of the same cores.
- Convolutions inside a `cond` or a loop body run about 15x slower than at the top level of a
  program (the Doom DQN update: 68 ms alone, 1,060 ms inside a cond or a one-trip scan), so
  the host loop gates `learning_starts` on the host and one-trip scans are plain calls.

Another CPU. On 2026-12-23 the development machine (and so CI's) was a 2-core AMD EPYC with
AVX2 and no AVX-512 or AMX. The four goal benchmarks ran there too (`benchmarks/run_all.py --only
learner,seed_scaling,peer,cheetah --results benchmarks/results/amd-epyc --docs no`, 15:25-16:07
UTC, idle machine; tables in `benchmarks/results/amd-epyc/summary.md`; the tables below stay
the Xeon's):
- float32 matmul peak 176 GFLOP/s over both cores (Xeon 273); the DDPG update at 256 rows
  reaches 79% of it per core (the learner goal holds), at 64 rows 55%.
- bfloat16 has no hardware there: the update at 256 rows runs at 0.51x float32 (processes per
  core), and every bfloat16 row of the other tables is slower than its float32 one. The CLI
  warns when a run asks for bfloat16 on a CPU without `amx_bf16` / `avx512_bf16`
  (`rmjax/cli/precision.py`).
- swimmer CRM seeds, float32: 1 seed 275 env steps/s, 8 seeds 626 (processes, 2.28x) and 655
  (inline, 2.38x); 21 of 21 runs finished, no watchdog restart, so no hang on this CPU either.
- peer: SB3 377 (torch threads 2) / 349 (1 thread) env steps/s, rmjax float32 5 seeds 1,215:
  3.22x / 3.48x.
- cheetah-rm1, 4 seeds, float32: CPB 965 (processes) / 1,161 (inline), CRM 662 / 647.
- breakdown (`bench_breakdown.py --results benchmarks/results/amd-epyc`, 16:23-16:34 UTC): the
  50 updates are 82-89% of an iteration and linear in the seeds (swimmer CRM: 2.70 ms per env
  step for one seed, 10.41 for four); the physics of four vmapped swimmer seeds costs 1.04 ms
  per step against 0.56 for one. (The one-seed collect cell, 1.06 ms, is inconsistent with
  the rest of its column, whose parts then add to 114%: read it as noise.)

What bounds the three goals still open (seed scaling 3x, peer 5x in float32, cheetah CRM
1,500 env steps/s), counted in the learner's matmul FLOPs alone (`bench_learner.py`'s count;
the Baselines schedule makes 0.5 updates per env step) against the float32 peak of both cores:
- Seed scaling: 3x the 1-seed rate is 1,497 env steps/s on the Xeon (825 on the EPYC), whose
  256-row updates are 264 GFLOP/s (146): 97% (83%) of the peak, 135% (105%) of both cores at
  the learner's measured efficiency, before any physics. In bfloat16 on the Xeon, at the
  measured 310 GFLOP/s float32-equivalent, the updates take 85% of both cores and the physics
  about 20% more (0.27 ms per seed-step in the breakdown table). Vmapping seeds cannot beat
  this on a CPU: one seed's update already keeps a core's matmul units 72-79% busy. Nor does
  the rest of the loop scale by 3x: in the breakdown table, collecting (physics, RM, CRM rows,
  replay) costs 0.340 ms per step for one seed and 1.106 ms for four vmapped seeds on the
  Xeon (0.277 per seed), so 8 seeds over 2 cores would collect only 2.5x as fast as one.
- cheetah-rm1 CRM (2 RM states, 200-row updates of 285 MFLOP): 1,500 env steps/s need
  213 GFLOP/s, 78% of the Xeon's peak (109% at the measured efficiency) and 121% of the EPYC's.
- Peer: 5x SB3 in float32 needs 2,065 env steps/s on the Xeon, 64-row updates of 91 GFLOP/s:
  55% of both cores at the measured 64-row efficiency, plus about 28% for the physics. Not
  ruled out there (rmjax reached 1,716); on the EPYC (1,885 needed) the updates alone take 86%.
"""


def readme_section(docs: dict) -> str:
    """The short version for the top-level README: headline numbers and ratios."""
    lines = ["## Performance", ""]
    lines += [f"Measured by `make bench` (`benchmarks/run_all.py`, or one benchmark of it) on "
              f"{machine_line(docs)}. Each section of [docs/performance.md](docs/performance.md) "
              "names the exact command, date and commit, with the full tables, method and "
              "caveats.", ""]
    if "training" in docs:
        lines += [readme_training_table(docs["training"]), ""]
    bullets = readme_bullets(docs)
    lines += [f"- {b}" for b in bullets]
    return "\n".join(lines).rstrip()


def readme_training_table(doc: dict) -> str:
    by = {}
    for r in doc["records"]:
        p = r["params"]
        if not p.get("task_learner", True):  # the tasks' own learners only (docs: all)
            continue
        key = (p["env"], p["seeds"], p["devices_available"], p["devices_used"])
        by.setdefault(key, {})[p["algo"]] = median_of(r, "env_steps_per_s")
    rows = []
    for (env, seeds, avail, used), rates in by.items():
        cpb, crm = rates.get("cpb"), rates.get("crm")
        ratio = f"{crm / cpb:.2f}" if cpb and crm else "–"
        rows.append([env, seeds, f"{used} of {avail}", num(cpb), num(crm), ratio])
    return ("Whole training loop, environment steps/s (all seeds together):\n\n"
            + table(["task", "seeds", "devices used / exposed", "CPB", "CRM", "CRM / CPB"],
                    rows))


def readme_bullets(docs: dict) -> list[str]:
    bullets = []
    if "sample_efficiency" in docs:
        by = {(r["params"]["env"], r["params"]["algo"]): r for r in
              docs["sample_efficiency"]["records"]}
        for env, milestone, what in (("office-t3", "optimal_greedy", "an optimal greedy policy"),
                                     ("swimmer-circle", "first_lap", "the first lap")):
            got = {a: by[(env, a)] for a in ("cpb", "crm") if (env, a) in by}
            if len(got) < 2:
                continue
            parts = []
            for algo, r in got.items():
                v = r["metrics"][milestone]
                med = num(v["median_steps"]) if v["median_steps"] is not None \
                    else f"> {num(r['params']['steps'])}"
                parts.append(f"{algo.upper()} {med}")
            n = got["crm"]["params"]["seeds"]
            bullets.append(f"Sample efficiency, {env}: steps to {what} (median of {n} "
                           f"seed{'s' if n != 1 else ''}): {', '.join(parts)}.")
    if "crm_scaling" in docs:
        recs = docs["crm_scaling"]["records"]
        by = {(r["params"]["replay_mode"], r["params"]["rm_states"]): r for r in recs}
        states = sorted({r["params"]["rm_states"] for r in recs})
        lo, hi = states[0], states[-1]
        speed = []
        for mode in ("ground", "rows"):
            timed = sorted((r for r in recs if r["params"]["replay_mode"] == mode
                            and r["params"]["timed"]), key=lambda r: r["params"]["rm_states"])
            if len(timed) >= 2:
                a, b = timed[0], timed[-1]
                ratio = median_of(b, "env_steps_per_s") / median_of(a, "env_steps_per_s")
                speed.append(f"{mode} x {ratio:.2f} from U={a['params']['rm_states']} to "
                             f"U={b['params']['rm_states']}")
        mem = [f"{mode} {size(by[(mode, lo)]['metrics']['replay_bytes_per_env_step'])} -> "
               f"{size(by[(mode, hi)]['metrics']['replay_bytes_per_env_step'])}"
               for mode in ("ground", "rows") if (mode, lo) in by and (mode, hi) in by]
        text = "CRM against the number of RM states (swimmer_laps_rm, fixed 64-row batch): "
        if speed:
            text += f"steps/s {', '.join(speed)}; "
        bullets.append(text + f"replay bytes per env step from U={lo} to U={hi}: "
                       f"{'; '.join(mem)}.")
    if "seed_scaling" in docs:
        by = {}
        for r in docs["seed_scaling"]["records"]:
            rate = r["metrics"].get("env_steps_per_s")
            if rate and r["params"].get("layout", "processes") == "processes":
                by.setdefault((r["params"]["matmul_dtype"], r["params"]["seeds"]), []).append(rate)
        parts = []
        for dtype in ("float32", "bfloat16"):
            one = median_value(by.get((dtype, 1)))
            for seeds in sorted(s for d, s in by if d == dtype and s > 1):
                med = median_value(by[(dtype, seeds)])
                parts.append(f"{seeds} seeds {dtype} {num(med)} env steps/s"
                             + (f" = {med / one:.2f} x 1 seed" if one else ""))
        recs = docs["seed_scaling"]["records"]
        finished = sum(r["metrics"]["outcome"] == "finished" for r in recs)
        bullets.append("Swimmer CRM over one process per core (Baselines schedule, 256-row "
                       "batches): " + "; ".join(parts) + f"; {finished} of {len(recs)} runs "
                       "finished, " + f"{sum(r['metrics']['restarts'] for r in recs)} "
                       "watchdog restarts.")
    if "cheetah" in docs:
        by_layout: dict[str, list[str]] = {}
        for r in docs["cheetah"]["records"]:
            if r["metrics"].get("env_steps_per_s"):
                inline = r["params"].get("layout", "processes") != "processes"
                by_layout.setdefault("inline" if inline else "processes", []).append(
                    f"{r['params']['algo'].upper()} {r['params']['matmul_dtype']} "
                    f"{num(r['metrics']['env_steps_per_s'])}")
        names = {"processes": "one process per core",
                 "inline": "one process, two CPU devices (inline)"}
        if by_layout:
            bullets.append(f"cheetah-rm1 whole loop, 4 seeds (goal {CHEETAH_GOAL:,} env steps/s "
                           "in total), env steps/s: " + "; ".join(
                               f"{names[k]}: " + ", ".join(by_layout[k])
                               for k in ("processes", "inline") if k in by_layout) + ".")
    if "peer" in docs:
        notes = docs["peer"].get("notes", {})
        parts = []
        for label, key in (("float32", "ratio_rmjax_over_sb3"),
                           ("bfloat16 matmuls", "ratio_rmjax_bfloat16_over_sb3")):
            got = notes.get(key) or {}
            if got:
                parts.append(f"{label} " + " / ".join(
                    f"{v['aggregate']:.2f} x (torch threads {k})" for k, v in got.items()))
        if parts:
            bullets.append("Against Stable-Baselines3 DDPG at equal work (swimmer, batch 64, "
                           "rmjax 5 seeds against SB3's 1; goal >= 5 x, judged on float32): "
                           + "; ".join(parts) + ".")
    if "learner" in docs:
        parts = [f"{e['layout']}, batch {e['batch']} {e['dtype']}: {num(e['updates_per_s'])} "
                 f"updates/s = {100 * e['fraction']:.0f}% of {num(e['peak'] / 1e9)} GFLOP/s"
                 for e in learner_rows(docs["learner"])]
        if parts:
            bullets.append("DDPG learner (2 x 256) against the measured float32 matmul peak: "
                           + "; ".join(parts) + ".")
    if "compile" in docs:
        by = {(r["params"]["env"], r["params"]["cache"]): r["metrics"]["time_to_first_chunk_s"]
              for r in docs["compile"]["records"]}
        parts = [f"{env} {num(by[(env, 'cold')])} s cold, {num(by[(env, 'warm')])} s warm"
                 for env in ("swimmer-circle", "office-t3")
                 if (env, "cold") in by and (env, "warm") in by]
        if parts:
            bullets.append("Time to the first training chunk (build, init, trace, compile), "
                           "persistent compilation cache cold / warm: " + "; ".join(parts) + ".")
    if "physics" in docs:
        parts = [f"{r['params']['num_envs']} env(s) {num(median_of(r, 'env_steps_per_s'))} "
                 f"steps/s = {r['metrics']['speedup_vs_mujoco_c']:.2f} x"
                 for r in docs["physics"]["records"] if r["params"].get("engine") == "mjx"]
        if parts:
            bullets.append("MJX swimmer against a single-thread MuJoCo C loop: "
                           + "; ".join(parts) + ".")
    if docs.get("doom_pool", {}).get("records"):
        pool, train = [], []
        for r in docs["doom_pool"]["records"]:
            m, case = r["metrics"], r["case"]
            if m.get("per_core_efficiency") is not None:
                w, e = r["params"]["workers"], r["params"]["envs_per_worker"]
                pool.append(f"{w} worker{'s' * (w > 1)} x {e} env{'s' * (e > 1)} "
                            f"{100 * m['per_core_efficiency']:.0f}%")
            elif case.startswith("train-"):
                train.append(f"{r['params']['algo'].upper()} "
                             f"{num(median_of(r, 'env_steps_per_s'))}")
        if pool:
            bullets.append("ViZDoom pool (basic, random actions; goal >= 80% of one game's rate "
                           "per core used): " + ", ".join(pool) + "; whole doom-basic DDQN "
                           "training loop, env steps/s: " + ", ".join(train) + ".")
    return bullets


def replace_section(text: str, body: str) -> str:
    block = f"{START}\n{body}\n{END}"
    if START in text and END in text and text.index(START) < text.index(END):
        before, rest = text.split(START, 1)
        after = rest.split(END, 1)[1]
        return before + block + after
    return text.rstrip("\n") + "\n\n" + block + "\n"


def write_reports(results: pathlib.Path, docs: bool) -> list[pathlib.Path]:
    data = load(results)
    summary = summary_markdown(data)
    written = [results / "summary.md"]
    (results / "summary.md").write_text(summary)
    if docs:
        body = summary.split("\n", 1)[1]  # drop the "# Benchmark results" title
        PERFORMANCE_DOC.write_text(DOC_INTRO + body)
        README.write_text(replace_section(README.read_text(), readme_section(data)))
        written += [PERFORMANCE_DOC, README]
    return written


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--results", type=pathlib.Path, default=common.LOCAL_DIR)
    parser.add_argument("--docs", action="store_true",
                        help="also write docs/performance.md and the README section")
    args = parser.parse_args(argv)
    for path in write_reports(args.results, args.docs):
        print(path)


if __name__ == "__main__":
    main()
