"""The browser viewer of ``facefactor serve``: a three.js page over a small stdlib HTTP server.

A user picks a run, loads a face from a store (by index) or uploads an OBJ/PLY, or uploads a raw
scan (any mesh or point cloud: the run's model is fitted to it and the fitted face stands in for
it, beside the scan's points coloured by their residuals), and sees the input,
its reconstruction, the edited face and, for models that disentangle, its identity and expression
meshes side by side (one shared orbit camera). Sliders move each code (identity, expression,
latent, each part) along its first principal directions; a slider sets the expression intensity;
a second face lends its expression; a checkbox colours the reconstruction by its per-vertex error
and the edited face by its distance to the input; a button downloads the edited face as OBJ.
:mod:`.session` computes (through :mod:`facefactor.apps`), :mod:`.server` serves.

Why this base and not viser. Both were tried (viser 1.1.1 with a mesh, a slider and an upload
button; a three.js page over ``http.server``), both rendered in Debian's headless Chromium with
SwiftShader WebGL. The page of our own won on four counts:

1. Security we can state and test. viser's upload button streams a file of any size into memory
   before the application sees it (no size cap in its API), and its HTTP side is its own; here an
   upload's ``Content-Length`` is refused over the cap before the body is read, static files come
   from a fixed table (no URL becomes a path), and the ``Host`` header is checked on loopback.
2. A plain JSON API (``/api/compute``, ``/api/download``, ...) that unit tests drive without a
   browser, and a page whose controls are ordinary ``<input>`` elements with ids, which the browser
   test drives as a user would (keyboard on a range input, a file input, a download).
3. Dependencies: nothing beyond the standard library in Python (viser brought about 25 packages:
   websockets, msgspec, pillow, imageio, rich, requests, ...). On this loaded 2-core machine the
   page is drawn about 1 s after navigation; viser's React client took about 19 s from browser
   launch to a drawn mesh (one try, a 5 s settle included).
4. The few hundred lines of page are ours to keep in step with the models (parts, intensity,
   transfer), not a widget set to map onto.

The cost: three.js (its ES modules ``three.module.js``, ``three.core.js`` and ``OrbitControls.js``)
comes from the npm package ``three``, installed at set-up by ``make setup`` into
``<venv>/share/facefactor-viewer`` (or pointed at by ``$FACEFACTOR_THREE``); none of it is in the
repository. See docs/viewer.md.
"""

from facefactor.viz.viewer.server import THREE_ENV, THREE_VERSION, ViewerServer, find_three, make_server
from facefactor.viz.viewer.session import (DEFAULT_FIT_TIMEOUT, DEFAULT_MAX_UPLOAD_BYTES, UPLOAD_SUFFIXES, ViewerApp,
                                           ViewerBusy, ViewerRun)

__all__ = [
    "DEFAULT_FIT_TIMEOUT",
    "DEFAULT_MAX_UPLOAD_BYTES",
    "THREE_ENV",
    "THREE_VERSION",
    "UPLOAD_SUFFIXES",
    "ViewerApp",
    "ViewerBusy",
    "ViewerRun",
    "ViewerServer",
    "find_three",
    "make_server",
]
