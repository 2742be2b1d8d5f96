from mrgpd.parallel import map_in_threads, split_ranges


def test_split_ranges_cover_the_range_once_in_order():
    for n, threads in ((0, 2), (10, 2), (127, 2), (128, 2), (1000, 3), (1000, 1)):
        parts = split_ranges(n, threads)
        assert parts[0][0] == 0 and parts[-1][1] == n
        assert all(a[1] == b[0] for a, b in zip(parts, parts[1:]))
        assert len(parts) <= max(1, threads) and (len(parts) == 1 or min(b - a for a, b in parts) >= 64)
    assert len(split_ranges(1000, 2)) == 2 and split_ranges(100, 2) == [(0, 100)]


def test_map_in_threads_keeps_order():
    assert map_in_threads(lambda k: k * k, 7, 3) == [k * k for k in range(7)]
    assert map_in_threads(lambda k: k, 0, 2) == []
