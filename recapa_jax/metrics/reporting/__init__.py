"""Reporting layer: result objects and their JSON layout (:mod:`.estimates`), assembly of
a level's result with the reasons for undefined numbers (:mod:`.assemble`), model
comparisons (:mod:`.compare`), grouping (:mod:`.groups`), the matching-robustness
report (:mod:`.robustness`), intervals over training seeds (:mod:`.over_seeds`) and
EPR / PAC curves (:mod:`.curves`)."""
