"""Least-squares machinery shared by the multilateration and wMPS engines.

* :mod:`.statistics` - global variance test, Baarda's w-test, redundancy numbers;
* :mod:`.schur` - Gauss-Newton / Levenberg-Marquardt with Schur elimination of small
  per-point blocks (``schur_lm``, ``normal_blocks``, ``reduce_normal``,
  ``schur_covariance``, ``hat_diagonal``, ``constrained_inverse``), batched over trials,
  and the batched symmetric 3x3 inverses ``inv_sym3`` / ``inv_sym3_unguarded``;
* :mod:`.robust` - Huber IRLS weights.
"""
