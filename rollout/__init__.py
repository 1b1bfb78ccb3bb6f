"""The black box and where it runs: the plain worker (:mod:`.worker`), the pools
of a step's runs (:mod:`.pool`), evaluation workers (:mod:`.evaluator`) and every
Ray class with the Ray session (:mod:`.actor`). Imports common only, never
learner."""
