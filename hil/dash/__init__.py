"""``hil dash``: the tuning page of a running session, served from the workbench.

A small stdlib HTTP server (:mod:`.server`) on 127.0.0.1 serves one page (assets shipped in
``assets/``, nothing fetched at run time) that shows the controller's gains, its safety state
and live plots, and changes them through the admin protocol. The session token stays in
this process; the page gets a per-load CSRF token instead. :mod:`.feed` polls the
controller's ``status`` and ``trace`` (the decimated stream the control loop already keeps)
on one connection, whatever the number of open pages. See docs/dash.md.
"""
