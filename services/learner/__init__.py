"""The learner: agents and their update rules, importable without the bus.

* ``agent.Agent`` — the one interface (act, observe, update, save, load);
  ``factory.make_agent(cfg)`` builds the one ``cfg.learner.algo`` names.
* ``model`` — dynamics + SARSA value MLPs, their planning snapshot and rollout engine.
* ``replay`` — the single-shot buffer (stores the next action).
* ``mppi`` / ``maxdiff`` — the sampling planners; ``mbrl`` — the NN-MPPI/MaxDiff agent.
* ``sac`` — the model-free baseline (original SAC); ``pd`` — the classical baseline.
* ``planbench`` — ``softstewart bench planner``; the service lives in ``service``.
"""
