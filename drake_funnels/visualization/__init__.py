"""Watching episodes: Meshcat scenes and self-contained HTML pages, the primitive libraries in
3-D, matplotlib frames and GIFs, Chromium screenshots (``scenes``, ``episode``,
``meshcat_scene``, ``highway``, ``forest``, ``library``, ``animation``, ``browser``)."""
