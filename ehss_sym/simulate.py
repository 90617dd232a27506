"""Entry point of ``python -m ehss_sym.simulate`` (the command is :func:`ehss_sym.cli.main`).

The Python API function is ``ehss_sym.simulate`` (from the package, defined in
``ehss_sym.simulation``); this module only runs the command. Do not ``import
ehss_sym.simulate`` as a module (tests included): the import would bind the module to
the package attribute ``simulate`` and shadow the function. Tests call
``ehss_sym.cli.main([...])`` in-process or run ``python -m ehss_sym.simulate`` in a
subprocess.
"""
from .cli import main

if __name__ == "__main__":
    raise SystemExit(main())
