"""Match-point control (docs/control.md): a cheap preview records keyframes, the expensive
high-resolution run is steered to keep the preview's look. "The thesis" in this package is
S. B. Hallam, "Artistic Control with Sampling for Liquid Simulations", Undergraduate Research
Scholars Thesis, Texas A&M University, 2023 (section 2).

    points.py      match points and the placement strategies
    placement.py   node control.match_points (runs once)
    sampling.py    the samples D1, D2 and the sparsity test (eqs 10-13)
    keyframes.py   the /keyframes record and the track the HR run reads back
    recorder.py    node control.record (the preview's sink)
    correction.py  the minimum-norm correction, iterated over overlapping points
    controller.py  what the HR controllers share: the keyframe file, coverage, the points check
    matcher.py     nodes control.match (standard) and control.blend (blended matching)
    guide_grid.py  the guide grid: occupancy and momentum fields over the match-point region
    guide_region.py the region's grid and its weights W and S
    guide_block.py the fields over the box of cells they are not zero in
    guide_track.py the /guide record and the track the HR run reads back
    guide_solve.py the guided correction: position (transport) and low-pass velocity terms
    guide.py       node control.guide (guided matching, docs/control.md)
    native_match.cpp, native_guide.cpp (+ guide_*.h): their C++ kernels
"""
