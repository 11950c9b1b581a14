"""The picking workbench in the browser (``lasercal pick SESSION``).

:mod:`lasercal.web.server` is the HTTP layer only: a Starlette app (served by uvicorn) that checks the token and the
request size, routes each request to a :class:`lasercal.pipeline.workbench.Workbench` method and returns its
answer; the page (``static/``: hand-written HTML, JavaScript and CSS shipped as package data, no build step, no
network) only draws what the server sends and sends back clicks. Start with :func:`lasercal.web.server.serve`.
"""
