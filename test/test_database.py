"""The place database: exclusion boundaries, top-k, multi-run, atomic save/load, bad files."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from forestlpr_ros.config import DatabaseConfig
from forestlpr_ros.database import Match, PlaceDatabase
from forestlpr_ros.errors import BadDatabase

SECOND = 1_000_000_000
REPO = Path(__file__).resolve().parent.parent


def unit_rows(count: int, dim: int, seed: int = 0) -> np.ndarray:
    rows = np.random.default_rng(seed).standard_normal((count, dim)).astype(np.float32)
    return rows / np.linalg.norm(rows, axis=1, keepdims=True)


def filled(count: int = 20, dim: int = 16, **config) -> tuple[PlaceDatabase, np.ndarray]:
    database = PlaceDatabase(dim, 'model-a', DatabaseConfig(**config))
    rows = unit_rows(count, dim)
    for i, row in enumerate(rows):
        database.add(row, i * SECOND)
    return database, rows


def ids(matches: list[Match]) -> set[int]:
    return {m.id for m in matches}


def test_time_exclusion_boundary_is_inclusive_at_exactly_t():
    database, rows = filled(exclude_recent_s=5.0)
    # query at 12 s: entries stamped <= 7 s are >= 5 s older -> ids 0..7
    assert ids(database.search(rows[12], 12 * SECOND, 25)) == set(range(8))
    # one nanosecond earlier the entry at 7 s is only 4.999999999 s older
    assert ids(database.search(rows[12], 12 * SECOND - 1, 25)) == set(range(7))
    assert database.eligible_count(5 * SECOND - 1) == 0
    assert database.search(rows[0], 5 * SECOND - 1, 3) == []


def test_count_exclusion_boundary_and_combination():
    database, rows = filled(exclude_recent_s=0.0, exclude_recent_n=3)
    # the query at 10 s has 10 older entries (0..9); >= 3 submaps older -> 0..7
    assert ids(database.search(rows[3], 10 * SECOND, 25)) == set(range(8))
    # the same whether or not the query itself is already in the database (id 10 at 10 s)
    assert database.eligible_ranges(10 * SECOND) == [(0, 8)]
    both = PlaceDatabase(16, 'model-a', DatabaseConfig(exclude_recent_s=4.0, exclude_recent_n=3))
    for i, row in enumerate(rows):
        both.add(row, i * SECOND)
    assert both.eligible_ranges(10 * SECOND) == [(0, 7)]  # time is the tighter one here
    both.config.exclude_recent_n = 6
    assert both.eligible_ranges(10 * SECOND) == [(0, 5)]  # now the count is


def test_top_k_after_exclusion_is_the_exact_top_k_of_eligible_entries():
    dim = 16
    database = PlaceDatabase(dim, 'model-a', DatabaseConfig(exclude_recent_s=10.0))
    rows = unit_rows(60, dim, seed=3)
    query = rows[0]
    for i, row in enumerate(rows):
        # the 10 most recent entries are copies of the query: all must be excluded
        database.add(query if i >= 50 else row, i * SECOND)
    matches = database.search(query, 59 * SECOND, 5)
    eligible = rows[:50]  # stamps <= 49 s
    expected = np.argsort(-(eligible @ query))[:5]
    assert [m.id for m in matches] == expected.tolist()
    assert len(matches) == 5 and all(m.stamp_ns <= 49 * SECOND for m in matches)
    assert matches[0].id == 0 and matches[0].distance == pytest.approx(0.0, abs=1e-6)
    distances = [m.distance for m in matches]
    assert distances == sorted(distances)


def test_distances_are_cosine_distances():
    database = PlaceDatabase(3, 'model-a', DatabaseConfig(exclude_recent_s=0.0))
    database.add(np.array([2.0, 0.0, 0.0]), 0)  # normalised on the way in
    database.add(np.array([0.0, 1.0, 0.0]), 1)
    database.add(np.array([-1.0, 0.0, 0.0]), 2)
    database.add(np.array([1.0, 1.0, 0.0]), 3)
    by_id = {m.id: m.distance for m in database.search(np.array([5.0, 0.0, 0.0]), 10, 4)}
    assert by_id[0] == pytest.approx(0.0, abs=1e-6)
    assert by_id[1] == pytest.approx(1.0, abs=1e-6)
    assert by_id[2] == pytest.approx(2.0, abs=1e-6)
    assert by_id[3] == pytest.approx(1.0 - np.sqrt(0.5), abs=1e-6)


def test_bad_inputs_are_bad_database_errors():
    database, rows = filled(count=3)
    with pytest.raises(BadDatabase, match='dimension'):
        database.add(np.ones(15), 10 * SECOND)
    with pytest.raises(BadDatabase, match='zero norm'):
        database.add(np.zeros(16), 10 * SECOND)
    with pytest.raises(BadDatabase, match='NaN'):
        database.add(np.full(16, np.nan), 10 * SECOND)
    with pytest.raises(BadDatabase, match='must not decrease'):
        database.add(rows[0], 1 * SECOND)  # older than the last entry of run 0
    with pytest.raises(BadDatabase, match='pose'):
        database.add(rows[0], 10 * SECOND, pose=np.eye(3))
    with pytest.raises(BadDatabase, match='scope'):
        database.search(rows[0], 10 * SECOND, scope='everything')
    database.add(rows[0], 1 * SECOND, run_id=1)  # another run may start earlier
    assert database.run_ids == [0, 1]


def test_multi_session_other_runs_have_no_time_exclusion(tmp_path):
    first, rows = filled(count=20, exclude_recent_s=600.0)
    first.save(tmp_path / 'db')
    database = PlaceDatabase.load(tmp_path / 'db', 'model-a', DatabaseConfig())
    new_rows = unit_rows(5, 16, seed=9)
    for i, row in enumerate(new_rows):
        assert database.add(row, i * SECOND, run_id=1) == 20 + i
    query = rows[4]
    # run 1 at 4 s: its own entries are all < 600 s older, run 0 is fully eligible
    matches = database.search(query, 4 * SECOND, 3, run_id=1)
    assert matches[0].id == 4 and matches[0].run_id == 0
    assert database.eligible_ranges(4 * SECOND, run_id=1) == [(0, 20)]
    assert database.search(query, 4 * SECOND, 3, run_id=1, scope='same_run') == []
    # much later, run 1's own entries become eligible too, and other_runs excludes them
    late = 700 * SECOND
    assert database.eligible_ranges(late, run_id=1) == [(0, 25)]
    assert ids(database.search(new_rows[2], late, 1, run_id=1, scope='same_run')) == {22}
    assert database.search(new_rows[2], late, 30, run_id=1, scope='other_runs')[-1].run_id == 0
    assert len(database.search(new_rows[2], late, 30, run_id=1, scope='other_runs')) == 20


def test_interleaved_runs_use_an_id_set_not_a_range():
    database = PlaceDatabase(8, 'model-a', DatabaseConfig(exclude_recent_s=5.0))
    rows = unit_rows(10, 8)
    for i, row in enumerate(rows):
        database.add(row, i * SECOND, run_id=i % 2)  # runs 0 and 1 alternate
    # run 0 query at 9 s: run 0 entries <= 4 s (ids 0, 2, 4) plus all of run 1
    expected = [(0, 1), (1, 2), (2, 3), (3, 4), (4, 5), (5, 6), (7, 8), (9, 10)]
    assert database.eligible_ranges(9 * SECOND, run_id=0) == [(0, 6), (7, 8), (9, 10)]
    assert sum(b - a for a, b in expected) == database.eligible_count(9 * SECOND, run_id=0)
    found = database.search(rows[6], 9 * SECOND, 10, run_id=0)
    assert ids(found) == {0, 1, 2, 3, 4, 5, 7, 9}


@pytest.mark.parametrize('kind', ['hnsw', 'ivf'])
def test_approximate_indexes_never_return_fewer_than_k_eligible(kind, tmp_path):
    dim, count = 16, 3000
    config = DatabaseConfig(
        index=kind,
        exclude_recent_s=2900.0,
        ivf_nlist=32,
        ivf_nprobe=1,
        ivf_train_size=2000,
        hnsw_ef_search=4,
    )
    database = PlaceDatabase(dim, 'model-a', config)
    rows = unit_rows(count, dim, seed=5)
    database.add_batch(rows, np.arange(count) * SECOND)
    assert database.index_kind == kind
    # only ids 0..99 are eligible for a query at 2999 s
    matches = database.search(rows[50], 2999 * SECOND, 25)
    assert len(matches) == 25 and all(m.id < 100 for m in matches)
    exact = np.argsort(-(rows[:100] @ rows[50]))[:25]
    assert matches[0].id == 50
    assert len(ids(matches) & set(exact.tolist())) >= 20
    database.save(tmp_path / kind)
    loaded = PlaceDatabase.load(tmp_path / kind, 'model-a', config)
    assert loaded.index_kind == kind
    assert [m.id for m in loaded.search(rows[50], 2999 * SECOND, 25)] == [m.id for m in matches]
    np.testing.assert_allclose(loaded.descriptor(7), rows[7], atol=1e-6)


def test_save_load_round_trip(tmp_path):
    database, rows = filled(count=12, exclude_recent_s=2.0)
    pose = np.eye(4)
    pose[:3, 3] = (1.0, 2.0, 3.0)
    cloud = np.random.default_rng(0).random((7, 4)).astype(np.float32)
    database.add(rows[0], 20 * SECOND, run_id=3, pose=pose, points=cloud)
    snapshot = database.save(tmp_path / 'db')
    assert snapshot.name == 'snapshot-000001'
    loaded = PlaceDatabase.load(tmp_path / 'db', 'model-a', database.config)
    assert len(loaded) == 13 and loaded.dim == 16 and loaded.identity == 'model-a'
    assert loaded.run_ids == [0, 3]
    np.testing.assert_array_equal(loaded.stamps_ns, database.stamps_ns)
    np.testing.assert_array_equal(loaded.entry_run_ids, database.entry_run_ids)
    np.testing.assert_array_equal(loaded.pose(12), pose)
    assert loaded.pose(0) is None and loaded.points(0) is None
    np.testing.assert_array_equal(loaded.points(12), cloud)
    for i in range(12):
        np.testing.assert_allclose(loaded.descriptor(i), rows[i], atol=1e-6)
    assert loaded.search(rows[5], 9 * SECOND, 4) == database.search(rows[5], 9 * SECOND, 4)
    # saving again replaces the snapshot; only the newest is kept
    loaded.add(rows[1], 30 * SECOND, run_id=3)
    assert loaded.save(tmp_path / 'db').name == 'snapshot-000002'
    names = sorted(p.name for p in (tmp_path / 'db').iterdir())
    assert names == ['CURRENT', 'snapshot-000002']
    assert len(PlaceDatabase.load(tmp_path / 'db')) == 14
    meta = json.loads((tmp_path / 'db' / 'snapshot-000002' / 'meta.json').read_text())
    assert meta['format_version'] == 1 and meta['count'] == 14 and meta['dim'] == 16


# argv: database folder, the fsync call to die at (0: none); prints the fsyncs made
FSYNC_KILLER = textwrap.dedent(
    """
    import os, signal, sys
    import numpy as np
    from forestlpr_ros.database import PlaceDatabase

    kill_at = int(sys.argv[2])
    real_fsync = os.fsync
    calls = [0]

    def fsync(fd):
        real_fsync(fd)
        calls[0] += 1
        if calls[0] == kill_at:
            os.kill(os.getpid(), signal.SIGKILL)
    """
)

KILL_SCRIPT = FSYNC_KILLER + textwrap.dedent(
    """
    database = PlaceDatabase.load(sys.argv[1], 'model-a')
    rows = np.random.default_rng(1).standard_normal((5, 16)).astype(np.float32)
    for i, row in enumerate(rows):
        database.add(row, (100 + i) * 1_000_000_000, points=np.ones((3, 4), np.float32))
    os.fsync = fsync
    database.save(sys.argv[1])
    print('fsyncs', calls[0])
    """
)


def test_kill_during_save_leaves_a_loadable_database(tmp_path):
    database, _ = filled(count=10)
    directory = tmp_path / 'db'
    database.save(directory)
    script = tmp_path / 'save_and_die.py'
    script.write_text(KILL_SCRIPT)
    env = {**os.environ, 'PYTHONPATH': str(REPO)}

    def run(kill_at: int) -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, str(script), str(directory), str(kill_at)],
            env=env,
            capture_output=True,
            text=True,
            timeout=60,
        )

    # a dry run in a copy counts the fsyncs of one complete save
    import shutil

    shutil.copytree(directory, tmp_path / 'copy')
    dry = subprocess.run(
        [sys.executable, str(script), str(tmp_path / 'copy'), '0'],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert dry.returncode == 0, dry.stderr
    total = int(dry.stdout.split()[-1])
    assert total >= 9  # 8 files + meta.json, directories and CURRENT
    seen = set()
    for kill_at in sorted({1, 2, total // 2, total - 2, total - 1, total}):
        result = run(kill_at)
        assert result.returncode == -signal.SIGKILL, result.stderr
        loaded = PlaceDatabase.load(directory, 'model-a')  # never raises
        seen.add(len(loaded))
        assert len(loaded) in (10, 15)
        if kill_at < total - 3:
            assert len(loaded) == 10  # the new snapshot was not yet current
    assert 10 in seen
    # a later save cleans up whatever the killed saves left behind
    PlaceDatabase.load(directory, 'model-a').save(directory)
    leftovers = [p.name for p in directory.iterdir() if p.name != 'CURRENT']
    assert len(leftovers) == 1 and leftovers[0].startswith('snapshot-')


def test_mismatched_and_corrupt_databases_are_rejected(tmp_path):
    database, _ = filled(count=6)
    directory = tmp_path / 'db'
    snapshot = database.save(directory)
    with pytest.raises(BadDatabase, match="identity 'model-a'.*'model-b'"):
        PlaceDatabase.load(directory, 'model-b')
    with pytest.raises(BadDatabase, match='no place database'):
        PlaceDatabase.load(tmp_path / 'nothing-here')

    def broken(mutate) -> Path:
        target = tmp_path / f'case{len(list(tmp_path.iterdir()))}'
        import shutil

        shutil.copytree(directory, target)
        mutate(target / snapshot.name)
        return target

    def flip_byte(folder: Path) -> None:
        path = folder / 'index.faiss'
        data = bytearray(path.read_bytes())
        data[len(data) // 2] ^= 0xFF
        path.write_bytes(bytes(data))

    def truncate(folder: Path) -> None:
        path = folder / 'stamps.npy'
        path.write_bytes(path.read_bytes()[:-8])

    def garbage_meta(folder: Path) -> None:
        (folder / 'meta.json').write_text('{"format": "forestlpr_place_db", "form')

    def other_version(folder: Path) -> None:
        meta = json.loads((folder / 'meta.json').read_text())
        meta['format_version'] = 99
        (folder / 'meta.json').write_text(json.dumps(meta))

    def missing_file(folder: Path) -> None:
        (folder / 'run_ids.npy').unlink()

    cases = [
        (flip_byte, 'corrupt'),
        (truncate, 'truncated'),
        (garbage_meta, 'not valid JSON'),
        (other_version, 'format version 99'),
        (missing_file, "lacks 'run_ids.npy'"),
    ]
    for mutate, message in cases:
        with pytest.raises(BadDatabase, match=message):
            PlaceDatabase.load(broken(mutate), 'model-a')
    dangling = tmp_path / 'dangling'
    dangling.mkdir()
    (dangling / 'CURRENT').write_text('snapshot-000042\n')
    with pytest.raises(BadDatabase, match='does not exist'):
        PlaceDatabase.load(dangling)


def test_database_benchmark_runs_tiny(capsys):
    from forestlpr_ros.cli.main import main

    argv = ['bench', 'database', '--dims', '16,8', '--sizes', '700,2000', '--approx-from']
    argv += ['2000', '--nlist', '8', '--queries', '3', '--adds', '2', '--recall-queries', '20']
    assert main([*argv, '--json']) == 0
    result = json.loads(capsys.readouterr().out)
    assert result['dim'] == 16 and set(result['by_dim']) == {'16', '8'}
    assert set(result['search_ms']) == {'700', '2000'} == set(result['add_ms'])
    assert result['index'] == {'700': 'flat', '2000': 'ivf'}
    assert 0.0 <= result['recall_at_1_approx'] <= 1.0
    assert all(value > 0 for value in result['search_ms'].values())


def test_atomic_writes_get_the_usual_file_mode(tmp_path) -> None:
    import stat

    from forestlpr_ros.io import atomic
    from forestlpr_ros.io.atomic import atomic_write_text

    atomic_write_text(tmp_path / 'a.json', '{}')
    expected = 0o666 & ~atomic._UMASK
    assert stat.S_IMODE((tmp_path / 'a.json').stat().st_mode) == expected


def test_saving_an_empty_database_keeps_the_map_as_a_backup(tmp_path):
    import stat

    from forestlpr_ros.database.snapshot import backups, keep_backup, stored_count
    from forestlpr_ros.io import atomic

    directory = tmp_path / 'db'
    database, rows = filled(count=7)
    first = database.save(directory)
    assert stat.S_IMODE(first.stat().st_mode) == 0o777 & ~atomic._UMASK  # not mkdtemp's 0700
    assert stored_count(directory) == 7 and backups(directory) == []

    empty = PlaceDatabase(16, 'model-a')
    empty.save(directory)  # what a save after a reset does
    assert len(PlaceDatabase.load(directory, 'model-a')) == 0
    (backup,) = backups(directory)
    assert backup.name == 'backup-000001'
    kept = PlaceDatabase.load(backup, 'model-a')  # a backup is a snapshot folder
    assert len(kept) == 7
    np.testing.assert_allclose(kept.descriptor(3), rows[3], atol=1e-6)

    # later saves never remove it, and never reuse its number
    for count in (0, 2):
        again, _ = filled(count=count) if count else (PlaceDatabase(16, 'model-a'), None)
        snapshot = again.save(directory)
        assert int(snapshot.name.split('-')[1]) > 1
    assert backups(directory) == [backup] and len(PlaceDatabase.load(backup)) == 7
    assert stored_count(directory) == 2

    # keeping the current snapshot explicitly (the node does it on its first save after a
    # reset) links its files, and is idempotent
    second = keep_backup(directory)
    assert second is not None and second != backup
    assert keep_backup(directory) == second
    current = directory / (directory / 'CURRENT').read_text().strip()
    assert os.stat(second / 'index.faiss').st_ino == os.stat(current / 'index.faiss').st_ino
    assert keep_backup(tmp_path / 'nothing') is None and stored_count(tmp_path / 'x') is None


def test_a_snapshot_folder_that_gets_saves_of_its_own_loads_its_newest(tmp_path):
    import shutil

    database, _ = filled(count=5)
    snapshot = database.save(tmp_path / 'db')
    copied = tmp_path / 'restored'
    shutil.copytree(snapshot, copied)  # restoring a backup: a bare snapshot folder
    loaded = PlaceDatabase.load(copied, 'model-a')
    assert len(loaded) == 5
    loaded.add(unit_rows(1, 16, seed=9)[0], 99 * SECOND)
    loaded.save(copied)
    assert len(PlaceDatabase.load(copied, 'model-a')) == 6  # CURRENT wins over meta.json


EMPTY_SAVE_SCRIPT = FSYNC_KILLER + textwrap.dedent(
    """
    os.fsync = fsync
    PlaceDatabase(16, 'model-a').save(sys.argv[1])  # a save after a reset
    print('fsyncs', calls[0])
    """
)


def test_kill_while_an_empty_save_keeps_the_backup_never_loses_the_map(tmp_path):
    import shutil

    from forestlpr_ros.database.snapshot import backups

    directory = tmp_path / 'db'
    filled(count=10)[0].save(directory)
    script = tmp_path / 'empty_save_and_die.py'
    script.write_text(EMPTY_SAVE_SCRIPT)
    env = {**os.environ, 'PYTHONPATH': str(REPO)}

    def run(target: Path, kill_at: int) -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, str(script), str(target), str(kill_at)],
            env=env, capture_output=True, text=True, timeout=60,
        )  # fmt: skip

    shutil.copytree(directory, tmp_path / 'copy')
    dry = run(tmp_path / 'copy', 0)
    assert dry.returncode == 0, dry.stderr
    total = int(dry.stdout.split()[-1])
    for kill_at in range(1, total + 1):
        target = tmp_path / f'kill{kill_at}'
        shutil.copytree(directory, target)
        assert run(target, kill_at).returncode == -signal.SIGKILL
        current = len(PlaceDatabase.load(target, 'model-a'))  # never raises
        kept = backups(target)
        assert current in (0, 10)
        # wherever it died, the 10 entries are loadable: as the current snapshot, or a backup
        assert current == 10 or [len(PlaceDatabase.load(b)) for b in kept] == [10]
        assert all(len(PlaceDatabase.load(b)) == 10 for b in kept)  # a backup is whole
