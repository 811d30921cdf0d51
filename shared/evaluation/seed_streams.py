"""The scene seeds of the grasp-evaluation stream, one per use, so that no choice is made on the
scenes a result is reported on.

Every simulated evaluation plays scenes of the evaluation stream (`episode.eval_stream`) at a
scene seed. Each use has its own seed, and nothing else plays its scenes:

- `TEST` (0): the reported results (`eval-grasp`, the studies' grasp evaluations), each test scene
  once per model and repeat.
- `TUNING` (1000, with `TUNING_SECOND` 2000, `TUNING_THIRD` 6000 and `TUNING_FOURTH` 7000 for a second
  look): choosing a policy's settings (the shipped `small-dgrasp-1v-pruned` was chosen on 1000); a
  policy change is checked on these. A later round of choices on 1000 is checked on a look no earlier
  round used (`tests/bench/choose_settled_policy.py`: rounds 1, 2 and 3 on 2000, 6000 and 7000).
- `PROBE` (3000): the convergence study's grasp probe at each budget.
- `DIAGNOSIS` (4000): `diagnose` and the comparison's diagnosis stages (held-out episodes that
  explain a result; they used 1000, tuning's, until the streams were separated).
- `VERIFICATION` (5000): checking that a faster planner plays the same episodes, and `make bench`'s
  timed evaluations; never for a choice.
"""

TEST = 0
TUNING = 1000
TUNING_SECOND = 2000
PROBE = 3000
DIAGNOSIS = 4000
VERIFICATION = 5000
TUNING_THIRD = 6000
TUNING_FOURTH = 7000
