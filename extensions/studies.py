"""studies.py -- the studies beyond the paper: their budgets, one registry and one runner.

    python -m extensions planning | planning_ablation | planning_paper             (planning.py)
    python -m extensions ppo_tuning | dyna_settings | imagination | budgets        (imagination.py)
    add --quick (tiny), --physics mpe2, --out DIR, --workers N, --fresh, --aggregate

Each study plans runs, run_all.run_sweep runs them (resumable: a JSON file per run), and its report's rows go to
OUT/study_NAME.csv and .md (common.py), beside its figure and CSV.
"""
import os
import shutil
import time

import run_all
from envs import DEFAULT_PHYSICS, _check
from extensions import imagination, planning
from extensions.common import write_report
from run_all import default_out, fmt_time, get_dataset, in_world, prepare_folder, report_failures

TUNED_STEPS = (2_500, 5_000, 10_000, 20_000, 50_000, 500_000)
# Every study's budget, full and quick (a smoke test: its ablation only the rows whose runs take their own paths).
STUDY_FULL = dict(name="full", seeds=10, n_episodes=1000, heldout_episodes=100, eval_episodes=200,
                  smawm_train={}, vae_train={}, mdrnn_train={}, planning_mpc={},
                  planning_sensitivity=dict(n_worlds=50, n_seqs=64), planner_seeds=10, ablation_seeds=3,
                  ablation_rows=tuple(planning.PLANNER_VARIANTS), planner_epochs=12, head_epochs=20,
                  budgets=dict(steps=TUNED_STEPS[:-1], max_epochs=120, rows=("mpc_plan", "mpc_plan_learned_reward")),
                  imagination=dict(seeds=10, dyna={}, ppo={}, dyna_budgets=TUNED_STEPS[:-2], tuned_steps=TUNED_STEPS,
                                   ppo_steps=(50_000, 500_000), settings_seeds=3,
                                   settings=tuple(imagination.DYNA_SETTINGS)),
                  ppo_tuning=dict(seeds=5, budgets=TUNED_STEPS, updates=(8, 80),
                                  grid=dict(num_envs=(4, 8, 16, 32, 64, 128, 256), rollout_len=(16, 32, 64),
                                            epochs=(3, 10), lr=(1e-3, 2.5e-3, 5e-3), anneal_lr=(True, False))))
STUDY_QUICK = dict(name="quick", seeds=2, n_episodes=40, heldout_episodes=10, eval_episodes=20,
                   smawm_train=dict(epochs=1), vae_train=dict(epochs=1), mdrnn_train=dict(epochs=1),
                   planning_mpc=dict(horizon=3, candidates=8, iterations=2), planner_epochs=1, head_epochs=1,
                   budgets=dict(steps=(2_500,), max_epochs=2, rows=("mpc_plan",)),
                   planning_sensitivity=dict(n_worlds=8, n_seqs=16), planner_seeds=2, ablation_seeds=2, ablation_rows=(
                       "mpc_plan", "mpc_plan_no_opponent", "mpc_plan_learned_reward", "mpc_plan_random_data"),
                   imagination=dict(seeds=2, dyna_budgets=(500,), ppo=dict(num_envs=32, rollout_len=128),
                                    ppo_steps=(4096, 8192), tuned_steps=(2_500,),
                                    settings_seeds=2, settings=("defaults", "horizon 30"),
                                    dyna=dict(real_steps=1000, first_episodes=4, episodes=3, dream_steps=512,
                                              first_epochs=1, epochs=1, head_epochs=1, gap_episodes=4,
                                              ppo_cfg=dict(num_envs=16, rollout_len=16, minibatches=2))),
                   ppo_tuning=dict(seeds=2, budgets=(2_500, 5_000), updates=(8, 80),
                                   grid=dict(num_envs=(4, 8), rollout_len=(16,), epochs=(3,), lr=(2.5e-3,),
                                             anneal_lr=(True,))))
STUDIES = {**planning.PLANNING, **imagination.IMAGINATION}  # name: (plan, report, title); RUN_COSTS: for the ETA
RUN_COSTS = {**dict.fromkeys(imagination.DYNA_AGENTS, 6.0), "dyna_wm": 2.5, **dict.fromkeys(planning.SIMULATORS, 1.0),
             **dict.fromkeys(planning.PAPER_MODELS, 4.0), **dict.fromkeys(planning.PLANNER_VARIANTS, 17.0)}


def execute_study_run(run, out):
    """run_sweep's worker: each kind of run by its study's executor; PPO on raw observations by run_all's."""
    c = run["config"]
    if c["model"] in planning.PLANNER_VARIANTS:
        return planning.execute_planner_run(run, out)
    if c["model"] in imagination.DYNA_AGENTS:
        return imagination.execute_dyna_run(run, out)
    if c["model"].startswith("mpc_") or c["model"] == "others_kstep":
        return planning.execute_mpc_run(run, out)
    return run_all.execute_run(run, out)                 # PPO on raw observations


def study_datasets(runs):
    """Every (setting, n_episodes, seed) the runs read, each once (a simulator reads no dataset)."""
    need = {}
    for c in (r["config"] for r in runs if "data" in r["config"]):
        extra = [*c["planner"]["data"], c["planner"]["opponent_data"]] if "planner" in c else []
        for d in (c["data"], dict(c["heldout"], setting=c["heldout"].get("setting", "expert")), *extra):
            need[d["setting"], d["n_episodes"], d["seed"]] = True
    return list(need)


def run_study(name, quick=False, physics=DEFAULT_PHYSICS, out=None, workers=None, fresh=False, aggregate=False):
    """Plan a study's runs, run what is not finished, write its report; aggregate: only the report, from OUT/runs."""
    plan, report, title = STUDIES[name]
    out = out or os.path.join(default_out(physics, quick), "studies", name)      # beside the main sweep's
    if aggregate:
        results = run_all.load_results(out)
        _check(results, "out", f"no result files in {os.path.join(out, 'runs')}")
        print(write_report(out, name, title, report(results, out)))
        return 0
    budget, t_start = in_world(STUDY_QUICK if quick else STUDY_FULL, physics), time.perf_counter()
    runs = plan(budget)
    code = prepare_folder(out, dict(kind=f"study {name}", budget=budget["name"], physics=physics), fresh,
                          lambda: shutil.rmtree(out))
    if code:
        return code
    need = study_datasets(runs)
    for setting, n_ep, seed in need:                    # made once, before the workers read them
        get_dataset(out, setting, n_ep, seed, physics)
    print(f"[study {name}] {len(need)} datasets ready ({physics} physics)", flush=True)
    done, failures = run_all.run_sweep(runs, out, workers or os.cpu_count() or 1, execute_study_run,
                                       lambda run: RUN_COSTS.get(run["config"]["model"]) or run_all.run_cost(run))
    results = [done[r["id"]] for r in runs if r["id"] in done]
    if results:
        print(write_report(out, name, title, report(results, out)))
    print(f"\n[study {name}] wall time {fmt_time(time.perf_counter() - t_start)}; "
          f"study_{name}.md / .csv / .png in {out}/")
    return report_failures(failures)
