"""The deployment files: Dockerfile, .dockerignore, compose and Kubernetes manifests, read and checked by tools.

Linters (hadolint, the compose-spec JSON schema, kubernetes-validate) run on the real files, and each is shown to
reject a broken one, so a pass means something. Cross-file properties tie the files to each other and to the
service: the port, the user, the model directory and the probes are the same everywhere.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import kubernetes_validate
import pytest
import yaml
from docker.utils.build import exclude_paths

from tests.fixtures.dockerfile import Stage, exec_form, read_stages
from tests.fixtures.scripts import load_script

ROOT = Path(__file__).resolve().parents[1]
K8S = ROOT / "deploy" / "kubernetes"
KUBERNETES_VERSION = "1.30.0"  # an old, still common cluster version: manifests valid there are valid later too
BIN = Path(sys.executable).parent


def _tool(name: str) -> str:
    """The path of a console script installed in this venv (dev extra)."""
    path = shutil.which(name, path=str(BIN)) or shutil.which(name)
    if path is None:
        raise FileNotFoundError(f"{name} is not installed; expected it from the dev extra in {BIN}")
    return path


@pytest.fixture(scope="module")
def stages() -> dict[str, Stage]:
    return {stage.name: stage for stage in read_stages(ROOT / "Dockerfile")[1]}


@pytest.fixture(scope="module")
def service_stage() -> Stage:
    return read_stages(ROOT / "Dockerfile")[1][-1]


def _env(stage: Stage) -> dict[str, str]:
    """The ``KEY=value`` pairs of a stage's ENV instructions."""
    env: dict[str, str] = {}
    for ins in stage.find("ENV"):
        for pair in ins.args.split():
            key, _, value = pair.partition("=")
            env[key] = value
    return env


def _documents(path: Path) -> list[dict[str, Any]]:
    return [doc for doc in yaml.safe_load_all(path.read_text(encoding="utf-8")) if doc]


def _k8s() -> dict[tuple[str, str], dict[str, Any]]:
    """Every manifest in deploy/kubernetes by (kind, name)."""
    return {(doc["kind"], doc["metadata"]["name"]): doc for path in sorted(K8S.glob("*.yaml"))
            for doc in _documents(path)}


# ---- Dockerfile ----

def test_hadolint_passes_on_the_dockerfile() -> None:
    result = subprocess.run([_tool("hadolint"), str(ROOT / "Dockerfile")], capture_output=True, text=True, check=False)
    assert result.returncode == 0, result.stdout + result.stderr


def test_hadolint_rejects_a_careless_dockerfile(tmp_path: Path) -> None:
    bad = tmp_path / "Dockerfile"
    bad.write_text("FROM debian:latest\nRUN apt-get update && apt-get install -y python3\nCMD python3\n")
    result = subprocess.run([_tool("hadolint"), str(bad)], capture_output=True, text=True, check=False)
    assert result.returncode != 0
    found = {code for code in ("DL3007", "DL3008", "DL3009", "DL3015", "DL3025") if code in result.stdout}
    assert found == {"DL3007", "DL3008", "DL3009", "DL3015", "DL3025"}, result.stdout


def test_default_target_is_the_service_on_debian_slim(stages: dict[str, Stage], service_stage: Stage) -> None:
    global_args, _ = read_stages(ROOT / "Dockerfile")
    assert service_stage.name == "service"
    assert global_args["BASE_IMAGE"] == "debian:bookworm-slim"
    assert stages["python"].base == "${BASE_IMAGE}"
    assert service_stage.base == "python"
    installs = " ".join(ins.args for ins in stages["python"].find("RUN"))
    assert "apt-get install -y --no-install-recommends python3 " in installs + " "
    assert "trainer" in stages


def test_service_image_installs_only_the_service_extra(stages: dict[str, Stage], service_stage: Stage) -> None:
    requirements = " ".join(ins.args for ins in stages["requirements"].find("RUN"))
    assert "requirements.py pyproject.toml service > /requirements-service.txt" in requirements
    venv_copy = stages["service-venv"].find("COPY")
    assert [ins.args for ins in venv_copy] == ["--from=requirements /requirements-service.txt /tmp/requirements.txt"]
    copies = [ins.args for ins in service_stage.find("COPY")]
    assert "--from=service-venv /opt/venv /opt/venv" in copies
    code = [args for args in copies if not args.startswith("--from")]
    assert code == ["${MODELS}/ /models/", "service/ service/"]  # no training/, no emulator/


def test_dependencies_are_installed_before_the_code_is_copied(service_stage: Stage, stages: dict[str, Stage]) -> None:
    lines = {ins.args: ins.line for ins in service_stage.find("COPY")}
    assert lines["--from=service-venv /opt/venv /opt/venv"] < lines["service/ service/"]
    trainer = stages["trainer"]
    pip = next(ins.line for ins in trainer.find("RUN") if "pip install" in ins.args)
    assert all(pip < ins.line for ins in trainer.find("COPY") if not ins.args.startswith("--from"))


def test_service_stage_runs_as_non_root_and_exposes_8000(service_stage: Stage) -> None:
    (user,) = service_stage.find("USER")
    uid = user.args.split(":")[0]
    assert uid.isdigit() and int(uid) >= 1000
    assert any(f"--uid {uid}" in ins.args and "useradd" in ins.args for ins in service_stage.find("RUN"))
    assert [ins.args for ins in service_stage.find("EXPOSE")] == ["8000"]
    assert _env(service_stage)["DPC_PORT"] == "8000"


def test_healthcheck_probes_healthz_with_python_not_curl(service_stage: Stage) -> None:
    (check,) = service_stage.find("HEALTHCHECK")
    argv = exec_form(check)
    assert " CMD [" in f" {check.args}"
    assert argv[:2] == ["python", "-c"]
    assert "/healthz" in argv[2] and "urlopen" in argv[2]
    assert "curl" not in check.args and "wget" not in check.args


def test_command_reads_models_and_workers_from_the_environment(service_stage: Stage) -> None:
    from service.__main__ import build_parser
    from service.settings import Settings

    env = _env(service_stage)
    assert env["DPC_MODEL_DIR"] == "/models" and env["DPC_WORKERS"] == "1"
    assert "model_dir" in Settings.model_fields  # DPC_MODEL_DIR is the service's own setting
    (cmd,) = service_stage.find("CMD")
    argv = exec_form(cmd)
    assert argv[:2] == ["sh", "-c"]
    words = argv[2].split()
    assert words[:4] == ["exec", "python", "-m", "service"]
    options = dict(zip(words[4::2], words[5::2], strict=True))
    assert options == {"--model-dir": '"$DPC_MODEL_DIR"', "--host": '"$DPC_HOST"', "--port": '"$DPC_PORT"',
                       "--workers": '"$DPC_WORKERS"'}
    parsed = build_parser().parse_args(["--model-dir", "/models", "--host", "0.0.0.0", "--port", "8000",
                                        "--workers", "3"])
    assert (parsed.model_dir, parsed.port, parsed.workers) == (Path("/models"), 8000, 3)


def test_trainer_stage_installs_torch_cpu_and_runs_train_policy(stages: dict[str, Stage]) -> None:
    trainer = stages["trainer"]
    assert [ins.args for ins in trainer.find("ENTRYPOINT")] == ['["train-policy"]']
    assert "deploy/train-policy /usr/local/bin/train-policy" in [ins.args for ins in trainer.find("COPY")]
    pip = next(ins.args for ins in trainer.find("RUN") if "pip install" in ins.args)
    assert '--extra-index-url "${TORCH_INDEX_URL}"' in pip
    assert [ins.args for ins in trainer.find("ARG") if ins.args.startswith("TORCH")] == [
        "TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu"]


# ---- .dockerignore ----

@pytest.fixture(scope="module")
def dockerignore() -> list[str]:
    lines = (ROOT / ".dockerignore").read_text(encoding="utf-8").splitlines()
    return [line.strip() for line in lines if line.strip() and not line.startswith("#")]


def _context(root: Path, patterns: list[str]) -> set[str]:
    return {path.replace("\\", "/") for path in exclude_paths(str(root), patterns) if (root / path).is_file()}


def test_dockerignore_keeps_data_artifacts_venvs_and_caches_out(tmp_path: Path, dockerignore: list[str]) -> None:
    files = ["pyproject.toml", "service/app.py", "service/__pycache__/app.cpython-311.pyc", "training/ssm.py",
             "emulator/loop/harness.py", "deploy/requirements.py", "deploy/train-policy", "deploy/models/README.md",
             "deploy/kubernetes/deployment.yaml", "data/sysid.csv", "data/sysid.meta.json",
             "artifacts/policy.onnx", "artifacts/ssm/model.pt", "artifacts/ssm/config.json", "reports/dpc/kpis.json",
             ".venv/bin/python", ".git/HEAD", ".pytest_cache/v/x", ".ruff_cache/x", "tests/test_x.py",
             "dpc_buildings.egg-info/PKG-INFO", "README.md", "Dockerfile"]
    for name in files:
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text("x")
    assert _context(tmp_path, dockerignore) == {
        "pyproject.toml", "service/app.py", "training/ssm.py", "emulator/loop/harness.py", "deploy/requirements.py",
        "deploy/train-policy", "deploy/models/README.md", "artifacts/policy.onnx",
        "Dockerfile"}  # the builder always sends the Dockerfile itself


def test_every_copy_source_of_the_dockerfile_is_in_the_context(tmp_path: Path, dockerignore: list[str]) -> None:
    tracked = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    for name in tracked:
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text("x")
    context = _context(tmp_path, dockerignore)
    global_args, stages = read_stages(ROOT / "Dockerfile")
    sources: list[str] = []
    for stage in stages:
        defaults = dict(arg.args.split("=", 1) for arg in stage.find("ARG") if "=" in arg.args)
        for ins in stage.find("COPY"):
            words = [word for word in ins.args.split() if not word.startswith("--")]
            if ins.args.startswith("--from"):
                continue
            sources += [word.replace("${MODELS}", defaults.get("MODELS", "")) for word in words[:-1]]
    assert sources, "the Dockerfile copies nothing from the context"
    for source in sources:
        prefix = source.rstrip("/")
        assert any(path == prefix or path.startswith(prefix + "/") for path in context), source


# ---- deploy/requirements.py ----

def test_requirements_are_the_extras_of_pyproject(tmp_path: Path) -> None:
    import tomllib

    script = load_script(ROOT / "deploy" / "requirements.py")
    ExtraError, requirements = script.ExtraError, script.requirements
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    service = requirements(ROOT / "pyproject.toml", ["service"])
    assert service == list(dict.fromkeys(project["dependencies"] + project["optional-dependencies"]["service"]))
    assert not [line for line in service if line.startswith(("torch", "onnx>", "onnx=", "scipy"))]
    trainer = requirements(ROOT / "pyproject.toml", ["training", "emulator"])
    assert "torch==2.13.0" in trainer and len(trainer) == len(set(trainer))
    with pytest.raises(ExtraError, match=r"extras \['gpu'\] are not defined .*expected some of \['dev', "):
        requirements(ROOT / "pyproject.toml", ["service", "gpu"])


# ---- docker-compose.yml ----

def test_compose_file_passes_the_compose_spec_schema() -> None:
    result = subprocess.run([_tool("check-jsonschema"), "--builtin-schema", "vendor.compose-spec",
                             str(ROOT / "docker-compose.yml")], capture_output=True, text=True, check=False)
    assert result.returncode == 0, result.stdout + result.stderr


def test_compose_schema_rejects_a_broken_file(tmp_path: Path) -> None:
    broken = tmp_path / "docker-compose.yml"
    broken.write_text("services:\n  service:\n    image: x\n    ports: 8000\n    healthcheck:\n      intervall: 5s\n")
    result = subprocess.run([_tool("check-jsonschema"), "--builtin-schema", "vendor.compose-spec", str(broken)],
                            capture_output=True, text=True, check=False)
    assert result.returncode == 1
    assert "ports" in result.stdout


def test_compose_wires_client_and_loadtest_to_the_service(service_stage: Stage) -> None:
    compose = _documents(ROOT / "docker-compose.yml")[0]
    services = compose["services"]
    service = services["service"]
    assert service["build"]["target"] == "service"
    (volume,) = service["volumes"]
    assert volume["target"] == _env(service_stage)["DPC_MODEL_DIR"] and volume["read_only"] is True
    assert service["ports"] == ["${DPC_PUBLISH:-127.0.0.1:8000}:8000"]
    assert "/readyz" in service["healthcheck"]["test"][-1]
    for name, profiles in (("emulator", None), ("loadtest", ["loadtest"]), ("trainer", ["train"])):
        assert services[name].get("profiles") == profiles, name
    for name in ("emulator", "loadtest"):
        command = services[name]["command"]
        assert command[command.index("--url") + 1] == "http://service:8000"
        assert services[name]["depends_on"] == {"service": {"condition": "service_healthy"}}
    assert "--allow-remote" in services["loadtest"]["command"]  # 'service' is not a loopback address
    assert services["trainer"]["build"]["target"] == "trainer"


@pytest.mark.parametrize("name", ["emulator", "loadtest"])
def test_compose_client_commands_parse_with_the_emulator_cli(name: str) -> None:
    from emulator.__main__ import build_parser

    service = _documents(ROOT / "docker-compose.yml")[0]["services"][name]
    assert service["entrypoint"] == ["python", "-m", "emulator"]
    args = build_parser().parse_args(service["command"])
    assert args.url == "http://service:8000" and str(args.out).startswith("/reports/")


# ---- deploy/kubernetes ----

@pytest.mark.parametrize("path", sorted(K8S.glob("*.yaml")), ids=lambda path: path.name)
def test_kubernetes_manifests_pass_strict_validation(path: Path) -> None:
    for doc in _documents(path):
        kubernetes_validate.validate(doc, KUBERNETES_VERSION, strict=True)


def test_kubernetes_validation_rejects_a_misspelled_field() -> None:
    deployment = _k8s()[("Deployment", "dpc-service")]
    broken = {**deployment, "spec": {**deployment["spec"], "replica": 3}}
    with pytest.raises(kubernetes_validate.ValidationError, match="replica"):
        kubernetes_validate.validate(broken, KUBERNETES_VERSION, strict=True)


def test_deployment_probes_resources_and_models_volume(service_stage: Stage) -> None:
    manifests = _k8s()
    pod = manifests[("Deployment", "dpc-service")]["spec"]["template"]["spec"]
    (container,) = pod["containers"]
    assert container["readinessProbe"]["httpGet"]["path"] == "/readyz"
    assert container["livenessProbe"]["httpGet"]["path"] == "/healthz"
    assert container["ports"][0]["containerPort"] == int(service_stage.find("EXPOSE")[0].args)
    assert pod["securityContext"]["runAsUser"] == int(service_stage.find("USER")[0].args.split(":")[0])
    assert set(container["resources"]) == {"requests", "limits"}
    env = {item["name"]: item for item in container["env"]}
    mount = next(m for m in container["volumeMounts"] if m["name"] == "models")
    assert mount["mountPath"] == env["DPC_MODEL_DIR"]["value"] == _env(service_stage)["DPC_MODEL_DIR"]
    assert mount["readOnly"] is True
    claim = next(v for v in pod["volumes"] if v["name"] == "models")["persistentVolumeClaim"]["claimName"]
    assert ("PersistentVolumeClaim", claim) in manifests


def test_service_hpa_and_job_refer_to_what_exists() -> None:
    manifests = _k8s()
    deployment = manifests[("Deployment", "dpc-service")]
    labels = deployment["spec"]["template"]["metadata"]["labels"]
    service = manifests[("Service", "dpc-service")]["spec"]
    assert service["selector"].items() <= labels.items()
    port_names = {p["name"] for p in deployment["spec"]["template"]["spec"]["containers"][0]["ports"]}
    assert service["ports"][0]["targetPort"] in port_names
    hpa = manifests[("HorizontalPodAutoscaler", "dpc-service")]["spec"]
    assert hpa["scaleTargetRef"] == {"apiVersion": "apps/v1", "kind": "Deployment", "name": "dpc-service"}
    assert hpa["metrics"][0]["resource"]["name"] == "cpu" and 1 <= hpa["minReplicas"] < hpa["maxReplicas"]
    job = next(doc for (kind, _), doc in manifests.items() if kind == "Job")["spec"]["template"]["spec"]
    (trainer,) = job["containers"]
    args = trainer["args"]
    out = args[args.index("--out") + 1]
    mounts = {m["name"]: m["mountPath"] for m in trainer["volumeMounts"]}
    assert out.endswith(".onnx") and Path(out).parent == Path(mounts["models"])
    assert args[args.index("--data") + 1].startswith(mounts["data"] + "/")
    claims = {volume["name"]: volume["persistentVolumeClaim"]["claimName"]
              for volume in job["volumes"] if "persistentVolumeClaim" in volume}
    assert claims["models"] == "dpc-models" and all(("PersistentVolumeClaim", c) in manifests for c in claims.values())


def test_compose_runs_the_plain_dpc_loop_of_the_makefile() -> None:
    """The compose client is the Makefile's DPC loop: the loop's own options (the client is plain: no feedback
    options exist to pass), its test weeks (LOOP_DAYS, LOOP_START), the service's URL."""
    import argparse
    import re

    from emulator.cli import loop as loop_command

    makefile = (ROOT / "Makefile").read_text()
    days, start = (re.findall(rf"^{name} +\?= (.+)$", makefile, flags=re.MULTILINE)[0]
                   for name in ("LOOP_DAYS", "LOOP_START"))
    command = _documents(ROOT / "docker-compose.yml")[0]["services"]["emulator"]["command"]
    assert command[0] == "loop"
    parser = argparse.ArgumentParser()
    loop_command.add_arguments(parser)
    args = parser.parse_args(command[1:])
    assert (args.controller, args.url, args.days, args.start) == ("dpc", "http://service:8000", float(days), start)
