"""The paper's experiments (Table I, Figs. 2-4, ablation, Proposition 2's variance ratio).

:mod:`.methods` names the compared predictors, :mod:`.episodes` runs one seeded episode as a pure function
of an :class:`~.runner.EpisodeTask`, :mod:`.runner` runs sweeps (process pool, resumable CSV), and
:mod:`.report` turns the CSVs into tables, PNG figures and ``results.md``; :mod:`.sweep` is Proposition 1's
dictionary sweep (``cert-mppi dictionary-sweep``).
"""
