"""The commands of ``python -m emulator`` (dispatched by ``emulator/__main__.py``), one module per command with
``HELP``, ``add_arguments(parser)`` and ``run(args) -> int``: ``generate.py``, ``loop.py``, ``compare.py``,
``loadtest.py``; ``option_types.py`` checks their numeric options. The commands are the interface: no Python API.
"""

__all__: list[str] = []
