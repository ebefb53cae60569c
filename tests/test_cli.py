"""The `dig` command line: doctor works, errors are one line with a non-zero exit, the command tree
(`dig data|train|eval ...`) parses and the old spellings run with one line naming the new one."""
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def run(*args):
    return subprocess.run([sys.executable, "-m", "fitting.cli", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)


def test_doctor_reports_a_working_render():
    r = run("doctor")
    assert r.returncode == 0, r.stderr
    assert "llvm_ad_rgb" in r.stdout or "cuda_ad_rgb" in r.stdout
    assert "13718 vertices" in r.stdout
    assert "(ok)" in r.stdout


def test_unknown_command_fails():
    r = run("no-such-command")
    assert r.returncode != 0


# ----------------------------------------------------------------- the command tree and its old spellings

import pytest  # noqa: E402

from fitting.cli import main  # noqa: E402

TREE = {"data": ("garments", "make", "preprocess", "import-cloth3d", "show"),
        "train": ("sdf", "weights", "displacement", "ensemble", "pose-prior"),
        "eval": ("models", "synthetic", "real")}
OLD = [(["preprocess"], "dig data preprocess"), (["cloth3d-import"], "dig data import-cloth3d"),
       (["train", "blend"], "dig train weights"), (["train", "deform"], "dig train displacement"),
       (["eval-synthetic"], "dig eval synthetic"), (["render-example"], "dig example")]


def _help(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main([*argv, "--help"])
    out = capsys.readouterr()
    return e.value.code, out.out, out.err


def test_main_help_lists_the_tree_and_no_old_spelling(capsys):
    code, out, _ = _help([], capsys)
    assert code == 0
    for name in ("data", "train", "eval", "fit", "batch", "doctor", "example"):
        assert f"\n    {name} " in out, name
    helps = {(): out}
    for group, names in TREE.items():
        code, helps[(group,)], _ = _help([group], capsys)
        assert code == 0 and all(f"\n    {n}" in helps[(group,)] for n in names), (group, helps[(group,)])
    for old, _ in OLD:  # no help lists an old spelling
        assert f"\n    {old[-1]}" not in helps[tuple(old[:-1])]


@pytest.mark.parametrize("argv", [["data", "preprocess"], ["data", "import-cloth3d"], ["train", "weights"],
                                  ["train", "displacement"], ["eval", "synthetic"], ["eval", "real"], ["example"]])
def test_new_spellings_parse(argv, capsys):
    code, out, err = _help(argv, capsys)
    assert code == 0 and out.startswith(f"usage: dig {' '.join(argv)} ") and err == ""


@pytest.mark.parametrize("old,new", OLD)
def test_old_spellings_run_the_new_command_with_one_line_naming_it(old, new, capsys):
    code, out, err = _help(old, capsys)
    assert code == 0 and out.startswith(f"usage: {new} ")
    assert err == f"dig: `dig {' '.join(old)}` is now `{new}`\n"
    code, out, err = _help(["-v", *old], capsys)  # after dig's own flags too
    assert code == 0 and out.startswith(f"usage: {new} ") and err.count("\n") == 1


def test_old_spelling_runs_its_command(tmp_path, capsys):
    assert main(["preprocess", str(tmp_path / "missing")]) == 2
    assert capsys.readouterr().err.splitlines() == [
        "dig: `dig preprocess` is now `dig data preprocess`",
        f"dig data preprocess: error: {tmp_path / 'missing'}: dataset folder not found"]


def test_displacement_names_its_weights_file_and_still_takes_blend(capsys):
    """`dig train displacement --weights-file FILE`; ``--blend FILE`` parses alike, left out of --help."""
    from fitting.cli import build_parser

    code, out, _ = _help(["train", "displacement"], capsys)
    assert code == 0 and "--weights-file" in out and "--blend" not in out and "runs/weights_CLASS/" in out
    for flag in ("--weights-file", "--blend"):
        args = build_parser().parse_args(["train", "displacement", "--garment", "upper", flag, "w.safetensors"])
        assert args.weights_file == "w.safetensors"
        notice = capsys.readouterr().err
        assert notice == ("dig: --blend is now --weights-file\n" if flag == "--blend" else "")
    args = build_parser().parse_args(["fit", "--seg", "s.png", "--out", "o", "--choose-after", "end"])
    assert args.pose_choice == "end" and capsys.readouterr().err == "dig: --choose-after is now --pose-choice\n"
    assert build_parser().parse_args(["train", "displacement", "--garment", "upper"]).weights_file is None


@pytest.mark.parametrize("recorded,today", [
    ("dig train blend --garment upper --steps 300", "dig train weights --garment upper --steps 300"),
    ("dig train deform --garment upper --blend runs/blend_upper/upper_skinning.safetensors --pose-freqs 6",
     "dig train displacement --garment upper --weights-file runs/blend_upper/upper_skinning.safetensors --pose-freqs 6"),
    ("dig train displacement --blend=runs/deform_upper/u.safetensors",
     "dig train displacement --weights-file=runs/deform_upper/u.safetensors"),
    ("dig train weights --garment lower", "dig train weights --garment lower"),
    ("dig fit --seg s.png --out runs/blend_x", "dig fit --seg s.png --out runs/blend_x"),
])
def test_recorded_commands_in_today_s_spelling(recorded, today):
    """Command and flag names change; the recorded paths (the folders the run wrote) do not."""
    from dig_models.commands import current_spelling

    assert current_spelling(recorded) == today


@pytest.mark.parametrize("argv,message", [
    (["eval", "synthetic", "--iters", "0"], "--iters must be >= 1, got 0"),
    (["eval", "synthetic", "--iters", "-5"], "--iters must be >= 1, got -5"),
    (["eval-synthetic", "--iters", "0"], "--iters must be >= 1, got 0"),
])
def test_eval_synthetic_refuses_non_positive_iters_before_any_work(argv, message, tmp_path, capsys):
    out = tmp_path / "eval"
    assert main([*argv, "--out", str(out), "--data", str(tmp_path / "no_data")]) == 2
    assert capsys.readouterr().err.splitlines()[-1] == f"dig eval synthetic: error: {message}"
    assert not out.exists()


def test_eval_synthetic_refuses_set_iters_zero(tmp_path, capsys):
    out = tmp_path / "eval"
    assert main(["eval", "synthetic", "--set", "iters=0", "--out", str(out)]) == 2
    assert capsys.readouterr().err == "dig eval synthetic: error: --set iters must be >= 1, got 0\n"
    assert not out.exists()


def test_eval_synthetic_takes_the_fit_flags_of_dig_fit(tmp_path, monkeypatch):
    """`dig eval synthetic` declares the fit flags `dig fit` and `dig batch` declare; the named
    ones reach every fit as FitConfig fields, ``--set`` last."""
    import fitting.eval_synthetic as es

    seen = {}
    monkeypatch.setattr(es, "run_eval", lambda *a, **kw: seen.update(args=a, **kw) or {"n_items": 0})
    monkeypatch.setattr(es, "table_markdown", lambda summary, n: "")
    assert main(["eval", "synthetic", "--out", str(tmp_path / "e"), "--iters", "12", "--seed", "3",
                 "--pose-choice", "end", "--collision-margin", "0.002", "--deterministic", "--no-latent-search",
                 "--set", "collision_margin=0.003", "--set", "spp=2"]) == 0
    assert seen["args"][3:5] == (12, 3) and seen["latent_search"] is False
    assert seen["overrides"] == {"pose_choice": "end", "collision_margin": 0.003, "deterministic": True, "spp": 2}

def test_eval_synthetic_iters_check_imports_nothing_heavy():
    r = subprocess.run([sys.executable, "-c", "import sys; from fitting.cli import main; "
                        "rc = main(['eval', 'synthetic', '--iters', '0', '--out', 'unused']); "
                        "print(rc, 'torch' in sys.modules)"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.stdout.split() == ["2", "False"], r.stderr


@pytest.mark.parametrize("flags", [["--iters", "0"], ["--set", "iters=-1"]])
def test_fit_benchmark_refuses_non_positive_iters(flags):
    r = subprocess.run([sys.executable, "benchmarks/fit.py", *flags], cwd=ROOT, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 2 and r.stderr.startswith("benchmarks/fit.py: error: ") and "must be >= 1" in r.stderr
    assert r.stderr.count("\n") == 1
