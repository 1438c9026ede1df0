"""The tests: folders mirror ``src/stigmarl/``. Packages (with ``__init__.py``), so test modules
may share basenames across folders and import shared helpers as ``tests.helpers``."""
