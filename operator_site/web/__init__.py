"""The browser operator console: the predictive display and the drive controls
as a web page served from the operator process (``tp-operator --ui web``).

* :mod:`operator_site.web.control`: what a page may say and who drives (no
  sockets: tested alone);
* :mod:`operator_site.web.server`: the HTTP and WebSocket server (aiohttp, in a
  thread of its own) and the hand-over from the control loop;
* ``static/``: the page itself, plain HTML, CSS and JavaScript, shipped with
  the package (no build step, nothing fetched from elsewhere).
"""
