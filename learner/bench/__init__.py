"""``rfp bench`` (:mod:`.bench`): where a training step's time goes. Its
configuration (:mod:`.config`), the Ray-free measurements (:mod:`.parts`,
:mod:`.reference`, :mod:`.steps`, :mod:`.processes`) and the report
(:mod:`.report`)."""
