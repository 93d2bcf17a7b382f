"""The whole run, with its settings.

In: a scene file (or a loaded ``Scene``) and ``Settings``. Out: a ``SceneSolution`` (the
settings as resolved, every stage's object, the image with its error estimate, the time per
stage). ``_settings`` declares and checks every option once, ``_presets`` and ``_policy``
make the ``auto`` choices, ``_size`` refuses a run too large for memory before the work, and
``_run`` runs the stages (``solve_scene``), so that the library and ``diffrad solve`` give one
answer.
"""
