"""The subcommands of ``diffproj`` (``diffproj/cli.py`` parses the arguments): ``plan``
in ``plan.py``; ``bench``, ``report``, ``render``, ``collect`` and ``train`` in ``driving.py``."""
