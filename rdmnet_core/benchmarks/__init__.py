"""Benchmarks as a library: trajectory metrics (:mod:`.trajectories`), registration sets (:mod:`.pairs`), the
odometry comparison table (:mod:`.compare`) and the suites built on them (:mod:`.suites`). The commands
(``rdmnet evaluate`` / ``rdmnet compare``) parse their arguments into the request dataclasses of these modules and
make one call; tools/ call the same functions.
"""


class EvaluationInputError(ValueError):
    """The inputs cannot be evaluated (the message says why and what to pass)."""
