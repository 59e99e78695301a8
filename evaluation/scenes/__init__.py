"""Scenes: one depth frame with several objects in, the described object out (issue 36).

``segment.find_candidates`` cuts a metric depth frame into candidate objects (support planes
removed, the rest clustered, clusters of the wrong physical size set aside);
``query.rank_scene`` ranks the candidates against a phrase through the grounder's own
single-image path (``Grounder.rank_scene`` delegates to it).
"""
