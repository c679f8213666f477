"""Round four: a damaged file never blocks a run. Each kind of file a run reads back (npz, csv, json, pt,
txt) goes through one reader of common.py; here a real file of each kind has its bytes changed at offsets
spread over it (a sweep), and the next command must recover from each: the run given again ends with the
metrics.csv of a run never stopped, or the file is written anew."""

import shutil
from dataclasses import replace

import numpy as np
import pytest

import common
import runs
from conftest import stop_at_first_checkpoint
import reacher

# the smallest run that writes a checkpoint (at step 60) with a replay file and a row before it
TINY = replace(reacher.Args(), total_timesteps=120, learning_starts=40, eval_every=60, eval_episodes=1,
               episode_len=30, batch_size=16, rewards=("dense",), seeds=(3,))


def damaged(data, offset, how):
    """`data` with its byte at `offset` changed: flipped (XOR 0xFF, never valid UTF-8), or a digit made the
    next digit and any other byte the next byte (text that still reads, a number that changed)."""
    out = bytearray(data)
    if how == "flip":
        out[offset] ^= 0xFF
    else:
        out[offset] = ord("0") + (out[offset] - ord("0") + 1) % 10 if chr(out[offset]).isdigit() else \
            (out[offset] + 1) % 256
    return bytes(out)


def offsets(data, count=6):
    return range(0, len(data), len(data) // count + 1)


@pytest.fixture(scope="module")
def whole_and_stopped(tmp_path_factory):
    """One run never stopped, and the same run stopped as a kill would right after its first checkpoint
    (its config.partial.json written as plan_runs writes it)."""
    tmp = tmp_path_factory.mktemp("sweep")
    exp = tmp / "reacher"
    args = replace(TINY, job=runs.RunOptions(run_dir=str(tmp)))
    (whole,) = runs.plan_runs(exp, args, {})
    reacher.train_run(args, whole)
    runs.release_lock(whole.out)
    shutil.move(whole.out, tmp / "whole")
    (stopped,) = runs.plan_runs(exp, args, {})
    runs.release_lock(stopped.out)
    with pytest.MonkeyPatch.context() as patch:
        stop_at_first_checkpoint(patch)
        with pytest.raises(KeyboardInterrupt):
            reacher.train_run(args, stopped)
    shutil.move(stopped.out, tmp / "stopped")
    return tmp / "whole", tmp / "stopped"


@pytest.mark.slow
@pytest.mark.parametrize("name", ["checkpoint.pt", "replay/60.npz", "metrics.partial.csv",
                                  "config.partial.json"])
@pytest.mark.parametrize("how", ["flip", "next"])
def test_a_file_a_run_resumes_from_changed_at_any_byte_never_changes_its_result(whole_and_stopped, tmp_path,
                                                                                capsys, name, how):
    """pt, npz, csv and json: the run reads its checkpoint whole and resumes, or names the file in one line
    and starts anew; either way it ends with the bytes of the run never stopped (a checkpoint records the
    rows of its metrics.partial.csv by their hash, so a changed digit there is not taken as the run's)."""
    whole, stopped = whole_and_stopped
    original = (stopped / name).read_bytes()
    anew = 0
    for offset in offsets(original):
        copy = tmp_path / f"at{offset}"
        shutil.copytree(stopped, copy)
        (copy / name).write_bytes(damaged(original, offset, how))
        capsys.readouterr()
        reacher.train_run(TINY, runs.Run("dense", 3, str(copy)))
        said = capsys.readouterr().out
        assert "Traceback" not in said and ("resumed from step 60" in said or "starts anew" in said), said
        anew += "starts anew" in said
        assert (copy / "metrics.csv").read_bytes() == (whole / "metrics.csv").read_bytes(), (offset, said)
        shutil.rmtree(copy)
    assert anew  # the sweep did damage what the run reads


@pytest.mark.slow
@pytest.mark.parametrize("how", ["flip", "next"])
def test_a_finished_runs_config_json_changed_at_any_byte_makes_it_run_again_to_the_same_bytes(
        whole_and_stopped, tmp_path, how):
    """json: a finished run whose config.json changed is never taken as finished with those settings: the
    next command runs it again, to the same metrics.csv."""
    whole, _ = whole_and_stopped
    original = (whole / "config.json").read_bytes()
    args = replace(TINY, job=runs.RunOptions(run_dir=str(tmp_path)))
    for offset in offsets(original):
        out = tmp_path / "reacher" / "dense" / "seed3"
        shutil.rmtree(out.parent, ignore_errors=True)
        shutil.copytree(whole, out)
        (out / "config.json").write_bytes(damaged(original, offset, how))
        (run,) = runs.plan_runs(tmp_path / "reacher", args, {})
        reacher.train_run(args, run)
        runs.release_lock(run.out)
        assert (out / "metrics.csv").read_bytes() == (whole / "metrics.csv").read_bytes(), offset
        assert (out / "config.json").read_bytes() == original


def wrong_kind(path):
    """The path made the other kind: a file a folder (with a file in it), a folder (or nothing) a plain file."""
    if path.is_file():
        path.unlink()
        path.mkdir()
        (path / "x").write_text("a file inside")
    else:
        runs.remove_path(path)
        path.write_text("a plain file")


@pytest.mark.slow
@pytest.mark.parametrize("name", ["checkpoint.pt", "replay/60.npz", "replay", "metrics.partial.csv",
                                  "timing.partial.csv", "config.partial.json", "tensorboard.partial",
                                  "tensorboard", "../seed3"])
def test_a_path_of_the_wrong_kind_in_a_stopped_run_is_damage_the_next_command_recovers_from(
        whole_and_stopped, tmp_path, capsys, name):
    """A stopped run's file that is a folder, or folder that is a file (or a file where its finished run's
    tensorboard/ goes): the next command says so in a line and ends with the bytes of the run never stopped;
    the command after it reuses that run."""
    whole, stopped = whole_and_stopped
    args = replace(TINY, job=runs.RunOptions(run_dir=str(tmp_path)))
    out = tmp_path / "reacher" / "dense" / "seed3"
    shutil.copytree(stopped, out)
    wrong_kind((out / name).resolve())
    capsys.readouterr()
    (run,) = runs.plan_runs(tmp_path / "reacher", args, {})
    reacher.train_run(args, run)
    runs.release_lock(run.out)
    said = capsys.readouterr().out
    assert "belongs, removed" in said and "Traceback" not in said, said
    assert (out / "metrics.csv").read_bytes() == (whole / "metrics.csv").read_bytes()
    assert (out / "tensorboard").is_dir() and runs.plan_runs(tmp_path / "reacher", args, {}) == []


@pytest.mark.slow
@pytest.mark.parametrize("name", ["config.json", "metrics.csv", "timing.csv", "tensorboard"])
def test_a_path_of_the_wrong_kind_in_a_finished_run_is_damage_the_next_command_recovers_from(
        whole_and_stopped, tmp_path, capsys, name):
    whole, _ = whole_and_stopped
    args = replace(TINY, job=runs.RunOptions(run_dir=str(tmp_path)))
    out = tmp_path / "reacher" / "dense" / "seed3"
    shutil.copytree(whole, out)
    wrong_kind(out / name)
    for run in runs.plan_runs(tmp_path / "reacher", args, {}):  # a folder's config.json, metrics.csv: again
        reacher.train_run(args, run)
        runs.release_lock(run.out)
    assert "belongs, removed" in capsys.readouterr().out
    assert (out / "metrics.csv").read_bytes() == (whole / "metrics.csv").read_bytes()
    assert (out / "config.json").is_file() and not (out / "tensorboard").is_file()


@pytest.mark.parametrize("name", ["figure.png", "summary.md", "script.txt", "demos.npz", "theta.pt", "."])
def test_a_path_of_the_wrong_kind_where_a_figure_or_the_cache_is_written_is_replaced_in_a_line(
        tmp_path, capsys, name):
    """The experiment's folder and the cache: a folder where a figure, a summary or a cached model belongs,
    or a file where the cache's folder belongs, is removed in a line and the file written."""
    folder = tmp_path / "runs" / ("cache/reacher" if name in ("demos.npz", "theta.pt", ".") else "reacher")
    folder.parent.mkdir(parents=True)
    if name == ".":
        folder.write_text("a plain file")
        path = folder / "demos.npz"
    else:
        path = folder / name
        path.mkdir(parents=True)
        (path / "x").write_text("a file inside")
    if path.parent.name == "reacher" and path.parent.parent.name == "runs":
        common.atomic_write(path, lambda tmp: open(tmp, "w").write("whole"))
        assert path.read_text() == "whole"
    else:
        runs.cached(path, lambda: dict(x=np.zeros(2)) if path.suffix == ".npz" else {"init": {}, "state": {}})
        assert path.is_file() and runs._readable(path)
    said = capsys.readouterr().out
    assert "belongs, removed" in said or "damaged cache file (it does not read), made again" in said


@pytest.mark.parametrize("how", ["flip", "next"])
def test_a_script_txt_changed_at_any_byte_is_written_anew(tmp_path, capsys, how):
    """txt: the mark of a script's folder, damaged, never stops the script (nor makes it refuse its own
    folder as another script's): it is written anew in one line."""
    args = replace(TINY, job=runs.RunOptions(run_dir=str(tmp_path)))
    owner = runs.experiment_dir(args, "reacher.py") / "script.txt"
    original = owner.read_bytes()
    for offset in range(len(original)):
        owner.write_bytes(damaged(original, offset, how))
        capsys.readouterr()
        runs.experiment_dir(args, "reacher.py")
        assert "written anew" in capsys.readouterr().out
        assert owner.read_bytes() == original


@pytest.mark.parametrize("read, data", [
    (common.read_text, b"\xff\xfe not UTF-8"),
    (common.read_csv, b"a," + b"b" * 200_000),  # a field over csv's limit
    (common.read_csv, b"\xff,1"),
    (common.read_json, b"{\"a\": 1"),
    (common.read_json, b"\x80"),
    (common.read_pt, b"PK\x03\x04 cut"),
    (common.read_pt, b""),
    (common.read_npz, b"not a zip"),
    (common.read_npz, b"PK\x03\x04\x14" + bytes(40)),
])
def test_each_reader_turns_what_a_damaged_file_raises_into_one_damaged_file_error(tmp_path, read, data):
    path = tmp_path / "file"
    path.write_bytes(data)
    with pytest.raises(common.DamagedFile, match=r"file: damaged, it does not read as .* \(\w+"):
        read(path)
    with pytest.raises(FileNotFoundError):
        read(tmp_path / "missing")
    assert common.read_if_whole(read, path, "default") == "default"
