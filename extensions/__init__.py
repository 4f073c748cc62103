"""extensions -- what goes beyond the paper, on top of the core's five files (which never import it).

    mpc.py       model-predictive control: the simulator, SMAWM and WM as models, opponent and reward heads
    dream.py     learning in imagination: the benchmark inside a world model, and the Dyna loop
    planner.py   the SMAWM that plans: the Markov input, one-hot actions and the k-step loss on top
    studies.py   the studies' budgets, registry and runner (common.py: what they share; planning.py, imagination.py)
    bench.py     timings: the environment, SMAWM's training step, MPC (`python -m extensions NAME | bench`: __main__.py)
"""
