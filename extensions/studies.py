"""studies.py -- the studies beyond the paper: their budgets, one registry and one runner.

    python -m extensions markov | small_sample | four_agents                       (followups.py)
    python -m extensions planning | planning_ablation | planning_paper             (planning.py)
    python -m extensions ppo_tuning | dyna_settings | imagination                  (imagination.py)
    add --quick (tiny), --physics mpe2, --out DIR, --workers N, --fresh

Each study plans runs (run_all.world_model_run), runs them with run_all.run_sweep (resumable, one JSON file
per run), and its report turns them into rows: the runner writes OUT/study_NAME.csv and .md (common.py)
beside the study's figure and its summary CSV.
"""
import os
import shutil
import time

import envs
import run_all
from extensions import followups, imagination, planner, planning
from extensions.common import write_report
from run_all import _check
from run_all import default_out, fmt_time, get_dataset, in_world, prepare_folder, report_failures

TUNED_STEPS = (2_500, 5_000, 10_000, 20_000, 50_000, 500_000)
# Every study's budget, at full size and quick (a smoke test); the protocol's own in run_all.FULL / QUICK.
STUDY_FULL = dict(name="full", seeds=10, n_episodes=1000, heldout_episodes=100, eval_episodes=200,
                  ppo=dict(total_steps=500_000), smawm_train={}, vae_train={}, mdrnn_train={},
                  markov_seeds=10, markov_horizon=10, small_seeds=5, small_ppo=dict(total_steps=300_000),
                  small_sizes=(1000, 300, 100, 30), tag_horizon=5, planning_mpc={},
                  planner_seeds=10, ablation_seeds=3, planner_epochs=12, head_epochs=20,
                  imagination=dict(seeds=10, reward_head_seeds=3, dyna={}, ppo={},
                                   ppo_steps=(50_000, 500_000), curve_every=8192, tuned_steps=TUNED_STEPS,
                                   settings_seeds=3, settings=tuple(imagination.DYNA_SETTINGS)),
                  ppo_tuning=dict(seeds=5, budgets=TUNED_STEPS, updates=(8, 80),
                                  grid=dict(num_envs=(4, 8, 16, 32, 64, 128, 256), rollout_len=(16, 32, 64),
                                            epochs=(3, 10), lr=(1e-3, 2.5e-3, 5e-3),
                                            anneal_lr=(True, False))))
STUDY_QUICK = dict(name="quick", seeds=2, n_episodes=40, heldout_episodes=10, eval_episodes=20,
                   ppo=run_all.QUICK["ppo"], smawm_train=dict(epochs=1), vae_train=dict(epochs=1),
                   mdrnn_train=dict(epochs=1), markov_seeds=2, markov_horizon=10, small_seeds=2,
                   small_ppo=dict(run_all.QUICK["ppo"], total_steps=16_384), small_sizes=(40, 10),
                   tag_horizon=5,
                   planning_mpc=dict(horizon=6, candidates=16, iterations=2),
                   planning_sensitivity=dict(n_worlds=8, n_seqs=16), planner_seeds=2, ablation_seeds=2,
                   planner_epochs=1, head_epochs=1,
                   imagination=dict(seeds=2, reward_head_seeds=2, ppo=dict(num_envs=32, rollout_len=128),
                                    ppo_steps=(4096, 8192), curve_every=4096, tuned_steps=(2_500,),
                                    settings_seeds=2, settings=("defaults", "horizon 30"),
                                    dyna=dict(real_steps=1000, first_episodes=4, episodes=3, dream_steps=512,
                                              first_epochs=1, epochs=1, head_epochs=1, gap_episodes=4,
                                              ppo_cfg=dict(num_envs=16, rollout_len=16, minibatches=2))),
                   ppo_tuning=dict(seeds=2, budgets=(2_500, 5_000), updates=(8, 80),
                                   grid=dict(num_envs=(4, 8), rollout_len=(16,), epochs=(3,), lr=(2.5e-3,),
                                             anneal_lr=(True, False))))
# name: (plan, report, title)
STUDIES = {**followups.FOLLOWUPS, **planning.PLANNING, **imagination.IMAGINATION}


def study_folder(out, name):
    """Where `python -m extensions NAME` keeps a study's runs: beside the main sweep's."""
    return os.path.join(out, "studies", name)


def execute_study_run(run, out):
    """run_sweep's worker: each kind of run by its executor; a world model and a PPO agent by run_all's."""
    c = run["config"]
    if c["model"] in planning.PLANNER_VARIANTS:
        return planning.execute_planner_run(run, out)
    if c["model"] in imagination.DYNA_AGENTS:
        return imagination.execute_dyna_run(run, out)
    if c["model"].startswith("mpc_") or c["model"] == "others_kstep":
        return planning.execute_mpc_run(run, out)
    options = "state_input" in c.get("smawm", {})                  # a model with the planner's options
    curve = imagination.held_out_curve if "curve_every" in c else None     # PPO's held-out learning curve
    return run_all.execute_run(run, out, planner.train_run if options else None, curve)


def study_run_cost(run):
    """Rough relative cost of a study's run, for the ETA."""
    model = run["config"]["model"]
    if model.startswith("dyna_"):
        return 2.5 if model == "dyna_wm" else 6.0
    if model.startswith("mpc_"):
        return 1.0 if model in planning.SIMULATORS else 17.0 if model.startswith("mpc_plan") else 4.0
    return run_all.run_cost(run)


def study_datasets(runs):
    """Every (setting, n_episodes, seed, scenario) the runs read, each once."""
    need = []
    for c in (r["config"] for r in runs if "data" in r["config"]):     # (a simulator reads no dataset)
        scenario = c["data"].get("scenario", run_all.DEFAULT_SCENARIO)
        extra = [*c["planner"]["data"], c["planner"]["opponent_data"]] if "planner" in c else []
        for d in (c["data"], dict(c["heldout"], setting=c["heldout"].get("setting", "expert")), *extra):
            if (d["setting"], d["n_episodes"], d["seed"], scenario) not in need:
                need.append((d["setting"], d["n_episodes"], d["seed"], scenario))
    return need


def aggregate_study(name, out):
    """A study's rows, tables and figure from every result file in OUT/runs (as the runner writes them)."""
    _, report, title = STUDIES[name]
    results = run_all.load_results(out)
    _check(results, "out", f"no result files in {os.path.join(out, 'runs')}")
    return write_report(out, name, title, report(results, out))


def run_study(name, quick=False, physics=envs.DEFAULT_PHYSICS, out=None, workers=None, fresh=False):
    """Plan a study's runs, run what is not finished, write its rows, tables and figure."""
    plan, report, title = STUDIES[name]
    out = out or study_folder(default_out(physics, quick), name)
    budget = in_world(STUDY_QUICK if quick else STUDY_FULL, physics)
    t_start = time.perf_counter()
    runs = plan(budget)
    code = prepare_folder(out, dict(kind=f"study {name}", budget=budget["name"], physics=physics), fresh,
                          lambda: shutil.rmtree(out))
    if code:
        return code
    need = study_datasets(runs)
    for setting, n_ep, seed, scenario in need:          # made once, before the workers read them
        get_dataset(out, setting, n_ep, seed, physics, scenario)
    print(f"[study {name}] {len(need)} datasets ready ({physics} physics)", flush=True)
    done, failures = run_all.run_sweep(runs, out, workers or os.cpu_count() or 1, execute_study_run,
                                       study_run_cost)
    results = [done[r["id"]] for r in runs if r["id"] in done]
    if results:
        print(write_report(out, name, title, report(results, out)))
    print(f"\n[study {name}] wall time {fmt_time(time.perf_counter() - t_start)}; "
          f"study_{name}.md / .csv / .png in {out}/")
    return report_failures(failures)
