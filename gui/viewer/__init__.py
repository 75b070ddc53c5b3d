"""``station-view``: a session, its processed outputs and its alignment in the browser (viser).

Modules: :mod:`.sources` finds what a path holds (session, processed output, alignment) and
reads it with the stages' own readers; :mod:`.frames` loads one frame's representation from
disk, reduced to a point budget, with prefetch; :mod:`.timeline` is the playback clock;
:mod:`.server` draws it all with viser; :mod:`.cli` is the command.
"""
