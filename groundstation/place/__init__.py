"""Place recognition: one component used twice, for the mapper's loop closures and the
localiser's global poses.

    features.py    ORB features of an image, as a keyframe carries them
    vocabulary.py  the vocabulary tree (hierarchical k-majority), quantisation, tf-idf, its file
    train.py       python -m groundstation.place.train: the shipped vocabulary, reproducibly
    index.py       the inverted file in SQLite (place_* tables), ranking by L1 tf-idf score
    verify.py      matches, P3P RANSAC (PoseLib), refinement, acceptance; the 2D-2D variant
    views.py       rendered views of a world as keyframes (training, tests, benchmarks)
    bench.py       python -m groundstation.place.bench: the figures
"""
