"""The whole pipeline from a scene file, with its settings: presets and every ``auto``
choice decided here, so that the library and the command line give one answer."""
