"""Training of both TransNet stages and the one-command recipe (docs/TRAINING.md).

``python -m export.train {data,stage1,stage2,export,validate,eval,report,all} --run-dir DIR``.
Modules: ``data`` (splits, the instance cache, patches), ``augment``, ``loop`` (the resumable
loop, checkpoints, logs, time budget), ``stage1`` (depth and normal nets), ``stage2`` (point
clouds from the frozen stage 1, targets, feature variants, the kept checkpoint), ``validation``
(the held-out shapes and their scores), ``recipe`` (the steps), ``report`` (the paper's tables).
"""
