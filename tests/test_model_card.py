"""The model card's training section from the weight files' own records (run folders gone)."""
import torch

from dig_models.garment_model import save_sdf, save_skinning
from dig_models.model_card import weight_lines
from dig_models.sdf import GarmentSDF, GarmentSDFConfig
from dig_models.skinning import GarmentSkinning, SkinningConfig


def _summary(command, seconds, **kw):
    return {"command": command, "garments": 3, "steps": 10, "complete": True, "seconds": seconds,
            "final": {"loss": 0.5}, **kw}


def test_weight_lines_list_every_recorded_training(tmp_path):
    save_sdf(tmp_path / "upper_sdf.safetensors", GarmentSDF(GarmentSDFConfig(width=8)), torch.zeros(3, 12), "upper",
             ["a", "b", "c"], extra={"training": _summary("dig train sdf --garment upper", 60.0, variant="full")})
    sk = GarmentSkinning(SkinningConfig(10, 4, weight_width=8, weight_depth=1, pose_width=8, pose_depth=1))
    save_skinning(tmp_path / "upper_skinning.safetensors", sk, "upper", extra={"training": {
        "blend": _summary("dig train blend --garment upper", 120.0, points=99),
        "ensemble": [_summary("dig train deform --garment upper --seed 0", 600.0, train_frames=40),
                     _summary("dig train deform --garment upper --seed 1", 1200.0, train_frames=50)]}})
    lines = weight_lines(tmp_path)
    assert len(lines) == 5
    assert lines[0].startswith("- `dig train sdf --garment upper`") and "1.0 min" in lines[0] and "upper_sdf" in lines[0]
    assert "99 target points" in lines[1] and "(its w(x))" in lines[1]
    # recorded under the old spelling, written in today's
    assert lines[1].startswith("- `dig train weights --garment upper`")
    assert lines[2].startswith("- `dig train displacement --garment upper --seed 0`")
    assert "member 1 of 2" in lines[2] and "40 train frames" in lines[2] and "20.0 min" in lines[3]
    assert "mean of the 2 members" in lines[4]


def test_weight_lines_read_today_s_stage_keys(tmp_path):
    """A file written today names its stages ``weights`` and ``displacement``."""
    sk = GarmentSkinning(SkinningConfig(10, 4, weight_width=8, weight_depth=1, pose_width=8, pose_depth=1))
    save_skinning(tmp_path / "lower_skinning.safetensors", sk, "lower", extra={"training": {
        "weights": _summary("dig train weights --garment lower", 60.0, points=7),
        "displacement": _summary("dig train displacement --garment lower --weights-file w.safetensors", 120.0,
                                 train_frames=30)}})
    lines = weight_lines(tmp_path)
    assert len(lines) == 2
    assert lines[0].startswith("- `dig train weights --garment lower`") and "(its w(x))" in lines[0]
    assert lines[1].startswith("- `dig train displacement --garment lower --weights-file w.safetensors`")
    assert "30 train frames" in lines[1]


def test_the_shipped_files_load_and_their_training_record_is_read():
    """The shipped skinning files (stages recorded as ``blend`` and ``deform``) load, and the card
    lists their w(x) and each Δx_θ member in today's spelling."""
    from dig_models.garment_model import load_skinning, training_record
    from dig_models.model_card import SHIPPED

    for cls in ("upper", "lower"):
        model, meta = load_skinning(SHIPPED / f"{cls}_skinning.safetensors")
        assert model.pose_displacement is not None and meta["garment_class"] == cls
        assert training_record(meta, "weights")["steps"] > 0
    lines = weight_lines(SHIPPED)
    for cls in ("upper", "lower"):
        mine = [ln for ln in lines if f"`{cls}_" in ln or f"--garment {cls} " in ln]
        assert any(ln.startswith(f"- `dig train weights --garment {cls} ") and "(its w(x))" in ln for ln in mine)
        members = [ln for ln in mine if "Δx_θ member" in ln]
        assert len(members) == 2
        assert all(ln.startswith(f"- `dig train displacement --garment {cls} ") and " --weights-file " in ln
                   and " --blend " not in ln for ln in members)
    assert not any("dig train blend" in ln or "dig train deform" in ln for ln in lines)
