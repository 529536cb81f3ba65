"""Every primary config composes, with every option of every config group it uses."""

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from omegaconf import OmegaConf

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
PRIMARY = sorted(p.stem for p in CONFIGS.glob("*.yaml"))
# Groups whose options are not meant to be swapped in from the command line of every script.
SKIP_GROUPS = {"hydra", "paths"}


def _groups():
    """Every option of every config group: the YAML files and the library presets of the ConfigStore."""
    from momoprt_torch.config_store import PRESETS

    groups = {d.name: {p.stem for p in d.glob("*.yaml")} for d in CONFIGS.iterdir()
              if d.is_dir() and d.name not in SKIP_GROUPS}
    for group, name, _ in PRESETS:
        groups.setdefault(group, set()).add(name)
    return {g: sorted(opts) for g, opts in groups.items()}


def _compose(name, overrides=()):
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        return compose(config_name=name, overrides=list(overrides), return_hydra_config=True)


@pytest.mark.parametrize("name", PRIMARY)
def test_primary_config_composes_and_resolves(name):
    cfg = _compose(name)
    assert "paths" in cfg and cfg.hydra.job.chdir is False
    plain = OmegaConf.to_container(cfg, resolve=False)
    # everything except Hydra's runtime interpolations resolves
    for key in plain:
        if key not in ("hydra", "paths"):
            OmegaConf.to_container(cfg[key], resolve=True) if OmegaConf.is_config(cfg[key]) else cfg[key]


def _group_cases():
    cases = []
    for name in PRIMARY:
        cfg = _compose(name)
        defaults = cfg.hydra.runtime.choices
        for group, options in _groups().items():
            if group in defaults and defaults[group] not in (None, "null"):
                cases += [(name, group, opt) for opt in options]
    return cases


@pytest.mark.parametrize("name,group,option", _group_cases())
def test_every_group_option_composes(name, group, option):
    cfg = _compose(name, [f"{group}={option}"])
    assert cfg.hydra.runtime.choices[group] == option


@pytest.mark.parametrize("name", PRIMARY)
def test_group_options_chosen_on_the_command_line_take_effect(name):
    """A primary config listing ``_self_`` after its groups must not set keys of those groups: its values
    would silently win over ``group=option`` (``train dataset=tiny`` used to keep n=128)."""
    defaults = OmegaConf.to_container(OmegaConf.load(CONFIGS / f"{name}.yaml")).get("defaults", [])
    names = [d if isinstance(d, str) else next(iter(d)) for d in defaults]
    if "_self_" not in names:
        return
    before = set(names[: names.index("_self_")]) - {"hydra", "paths"}
    primary = OmegaConf.to_container(OmegaConf.load(CONFIGS / f"{name}.yaml"))
    assert not before & set(primary), f"{name}.yaml sets {sorted(before & set(primary))} after choosing them"


def test_train_dataset_and_bake_options_replace_the_defaults():
    cfg = _compose("train", ["dataset=tiny", "bake=fast"])
    assert (cfg.dataset.n, cfg.bake.num_rays) == (6, 128)
    cfg = _compose("train")
    assert (cfg.dataset.n, cfg.bake.num_rays, cfg.dataset.faces_fraction) == (1280, 64, 1.0)
    cfg = _compose("train", ["experiment=fig3_ict"])  # the paper's setting keeps its own set and drivers
    assert (cfg.dataset.n, cfg.dataset.k, cfg.dataset.faces_fraction, cfg.bake.num_rays) == (
        600,
        3,
        0.0,
        1024,
    )
    assert cfg.regression.params == "shape:0-2,expression:0-2" and cfg.evaluation.settings[0] == "paper"


@pytest.mark.parametrize("override,count", [("regression.params=all", 157),
                                            ("regression.params={shape:all,expression:10}", 110),
                                            ("regression.params=[shape:0,expression:1]", 2),
                                            ('regression.params="shape:0-9,expression:all"', 67)])
def test_regression_params_accept_every_form_from_the_command_line(override, count):
    from momoprt_torch.transfer import parse_coefficients

    cfg = _compose("train", [override])
    spec = OmegaConf.to_container(cfg.regression, resolve=True)["params"]
    assert len(parse_coefficients(spec, 100, 57)) == count


def test_a_single_region_name_is_one_region():
    from momoprt_torch.checks import name_list

    cfg = _compose("train", ["regions=face"])
    assert name_list(cfg.regions, "regions") == ["face"]
    assert name_list(_compose("train", ["regions=[face,head_and_neck]"]).regions, "r") == [
        "face",
        "head_and_neck",
    ]
    assert name_list(_compose("train", ["regions=null"]).regions, "regions") is None
    with pytest.raises(ValueError, match="regions: expected one or more names"):
        name_list(_compose("train", ["regions=[]"]).regions, "regions")


def test_scripts_register_the_typed_settings_their_config_composes():
    """A config that composes a ConfigStore group (momoprt_torch.config_store) fails to compose unless its
    script registers the schemas first; every such script must."""
    import re

    from momoprt_torch.config_store import schemas

    groups = {g for g, _ in schemas()}
    scripts = Path(__file__).resolve().parents[1] / "scripts"
    users = set()
    for script in scripts.glob("*.py"):
        text = script.read_text()
        name = re.search(r'config_name="([^"]+)"', text)
        if name is None:
            continue
        cfg = OmegaConf.to_container(OmegaConf.load(CONFIGS / f"{name.group(1)}.yaml"))
        parents = [d for d in cfg.get("defaults", [])
                   if isinstance(d, str) and (CONFIGS / f"{d}.yaml").is_file()]
        chain = [cfg] + [OmegaConf.to_container(OmegaConf.load(CONFIGS / f"{d}.yaml")) for d in parents]
        used = {next(iter(d)).split("@")[0] for c in chain for d in c.get("defaults", [])
                if isinstance(d, dict)} & groups
        if used:
            users.add(script.name)
            assert "register_configs()" in text, f"{script.name}: composes {sorted(used)}, unregistered"
    assert {"fit.py", "reconstruction.py", "albedo.py", "benchmark_fit.py", "pareto.py", "table1.py",
            "mitsuba_compare.py"} <= users


@pytest.mark.parametrize("name", ["fit", "reconstruction", "albedo", "mitsuba_compare"])
def test_in_process_training_is_one_typed_node_with_the_bake_group(name):
    """momo_prt.train is TransferTraining (one home for its defaults) and its bakes come from the bake/ group,
    so a bake preset or a single option can be chosen from the command line and a misspelt key fails."""
    from momoprt_torch.experiments.training import TransferSource, TransferTraining

    cfg = _compose(name)
    quick = OmegaConf.load(CONFIGS / "bake" / "quick.yaml").num_rays
    assert OmegaConf.get_type(cfg.momo_prt) is TransferSource
    assert cfg.momo_prt.train.bake.num_rays == quick and cfg.momo_prt.train.bake.kind == "matrix"
    assert _compose(name, ["bake@momo_prt.train.bake=fast"]).momo_prt.train.bake.num_rays == 128
    assert _compose(name, ["momo_prt.train.dataset.n=8"]).momo_prt.train.dataset.k == 3
    with pytest.raises(Exception, match="datset"):
        _compose(name, ["momo_prt.train.datset=8"])
    settings = OmegaConf.to_object(cfg.momo_prt)
    assert isinstance(settings.train, TransferTraining) and settings.train.dataset["n"] in (128, 256)


def test_in_process_training_rejects_bad_settings_before_baking():
    from momoprt_torch.experiments.training import TransferTraining, ensure_transfer

    with pytest.raises(ValueError, match="params: expected 'all'"):
        TransferTraining(params="every")
    with pytest.raises(ValueError, match="momo_prt.train.evaluation: unknown option"):
        TransferTraining(evaluation={"distance": [1.0]})
    with pytest.raises(ValueError, match="momo_prt.train: unknown option"):
        ensure_transfer(None, None, "unused", "unused", {"num_rays": 16})


def test_the_fitter_defaults_live_in_fitter_options():
    """One source: every keyword default of Fitter is the FitterOptions field's, and the fitting configs
    compose that schema (a wrong type is refused at composition, not deep inside a fit)."""
    import dataclasses
    import inspect

    from hydra.errors import ConfigCompositionException

    from momoprt_torch.fitting import Fitter, FitterOptions

    params = inspect.signature(Fitter).parameters
    defaults = FitterOptions()
    for f in dataclasses.fields(FitterOptions):
        assert f.name in params, f.name
        if f.name in ("illumination", "full_prt"):  # None: the nested options' own defaults
            assert params[f.name].default is None
        else:
            assert params[f.name].default == getattr(defaults, f.name), f.name
    cfg = _compose("fit")
    assert OmegaConf.to_container(cfg.fitter)["antialias"] is True  # fitter=face_antialiased
    assert _compose("fit", ["fitter=default"]).fitter.antialias is False
    assert FitterOptions.coerce(OmegaConf.to_container(cfg.fitter)).image_regions == ["face"]
    with pytest.raises(ConfigCompositionException):
        _compose("fit", ["fitter.bands=three"])
