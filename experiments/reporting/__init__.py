"""The pieces of the experiments report (:mod:`experiments.report` writes it): the paper's numbers
(:mod:`.paper`), cell formatting (:mod:`.cells`), the cached results (:mod:`.results`), the tables
(:mod:`.tables`), the noise model (:mod:`.statistics`) and the expectation verdicts (:mod:`.verdicts`)."""
