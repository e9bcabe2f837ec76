"""``iik eval``: held-out evaluation of a model against generic IK and motion databases.

One concern per module: :mod:`.command` (the command line), :mod:`.heldout` (the truth),
:mod:`.methods` (every method answering each target alone), :mod:`.peers` (CCD, FABRIK, ikpy),
:mod:`.database` (the training frames as a motion database), :mod:`.scores` (the figures and
their table), :mod:`.tracked` (clips streamed in order: smoothness as well as accuracy) and
:mod:`.report` (the pictures). The solver never imports this package.
"""
