"""`sadgs view RUN`: the run in a browser (viser), queried by text.

The server holds the run's Gaussians and its semantic field; the browser draws the splats with WebGL, so the
server needs no GPU. Layout:
- `splats`: Gaussians → viser's splat arrays, the query recolouring and click picking (plain numpy, tested
  without a browser);
- `cameras`: OpenCV cameras ↔ viser poses, the scene's up direction and first view, the 2D panel's camera;
- `session`: what the viewer answers (queries, objects, picks, export, 2D panel) from a run folder;
- `app`: the viser scene and panel wired to a session; `command`: the `sadgs view` command.
"""
