"""Recovery's prior-free building blocks: global registration (:mod:`.global_registration`) and the verification
of its answers (:mod:`.verification`). Importing this package loads neither torch nor KISS-Matcher."""
from .global_registration import (GLOBAL_METHODS, GlobalAttempt, GlobalRegistration, GlobalRegistrationConfig,
                                  GlobalResult, KissMatcherConfig, global_register, network_yaw_hypotheses)
from .verification import VerificationConfig, Verdict, Verifier, above_ground, judge

__all__ = ["GLOBAL_METHODS", "GlobalAttempt", "GlobalRegistration", "GlobalRegistrationConfig", "GlobalResult",
           "KissMatcherConfig", "global_register", "network_yaw_hypotheses", "VerificationConfig", "Verdict",
           "Verifier", "above_ground", "judge"]
