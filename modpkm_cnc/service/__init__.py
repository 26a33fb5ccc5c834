"""REST job service (``modpkm-cnc serve``, see ``docs/service.md``).

``app`` (FastAPI routes, :func:`~modpkm_cnc.service.app.create_app`), ``store`` (SQLite job store),
``jobs`` (worker processes), ``pipeline`` (the only door to the other stages), ``models`` (HTTP
boundary), ``standin`` (a test double of the pipeline), ``commands`` (the ``serve`` subcommand).
Import :mod:`modpkm_cnc.service.app` explicitly: this package stays light for the CLI.
"""
