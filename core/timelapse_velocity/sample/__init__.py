"""The synthetic sample scene with ground truth and the ``demo`` command.

:mod:`.scene` writes a scene (``make_scene``; ``python -m timelapse_velocity.sample.scene
OUT``) from the procedural world of :mod:`.terrain`, ray cast by :mod:`.render`, with the
project files and truth of :mod:`.outputs`; :mod:`.family` varies it into a family of test
scenes; :mod:`.metrics` scores a finished run against the truth; :mod:`.demo` runs the
bundled sample and compares.
"""
