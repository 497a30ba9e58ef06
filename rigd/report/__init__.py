"""`rigd report RUN_DIR [RUN_DIR ...]`: one self-contained HTML page per call (pictures as
data: URIs, CSS inline, no script) that tells someone who was not there what ran, how it
ended, how well each segment held its speed, and what the tether did; with several runs, a
comparison of them by segment index.

facts.py gathers the numbers (no HTML, no matplotlib), pictures.py draws the PNGs (the
report's own and rigd.plots' pictures), html.py has the HTML building blocks and page.py
lays the page out; cli.py ties them together."""
