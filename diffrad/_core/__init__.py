"""The shared core, below every stage: user-facing errors (``_errors``), Mitsuba variant and
libLLVM selection (``_variant``, ``_llvm``), progress bars (``_progress``), image I/O
(``_imageio``) and image comparison (``_compare``). It imports no stage."""
