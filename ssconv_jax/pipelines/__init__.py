"""End-to-end pipelines (data -> training -> evaluation -> prediction) behind the CLI commands.

``scaffold`` (split, objects, augment, batches, capacities, predictor) and ``driver`` (fit, demo,
evaluation folders, Report) are shared by the three tasks; each task has a task module
(``instance_task``, ``category_task``, ``tracking_task``: data -> batches -> loss -> predictor)
and a run module (``instance_run``, ``category_run``, ``tracking_run``: config, train, evaluate,
demo); ``presets`` holds the typed demo presets and ``registry`` the table the CLI reads.
"""
