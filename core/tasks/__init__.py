"""Supervised gestures: the gesture interface (:mod:`.gesture`: effects a program yields, what comes
back, contexts), plan views (:mod:`.view`: drawing primitives), the registry of gestures
(:mod:`.registry`), steps and their state machine (:mod:`.steps`), one module per gesture
(:mod:`.retraction`, paper 003 Alg. 1), the :class:`~core.tasks.supervisor.Supervisor` that drives a
gesture's program one control period at a time, a scripted surgeon for tests and benchmarks
(:mod:`.scripted`), and the out-of-process renderer used when perception runs on a worker thread
(:mod:`.render_process`)."""
