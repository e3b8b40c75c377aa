"""`lego view`: a local web viewer of a scene's splats, segments per level, cameras and query answers.

Built on viser (`lego.view.app`) over the arrays of `lego.view.data`.
"""
