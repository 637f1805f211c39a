"""One module per ``hil`` verb (``up.py`` is ``hil up``): argument parsing and printing only;
the work is done by the runners, scenarios, replay, faults, sweep and bench packages and
``hil.invdyn``. Modules whose name starts with ``_`` hold what several verbs share (flags,
addresses) and are no verb; ``faults.py`` keeps the proxy verbs' address helpers under their
old import path."""
