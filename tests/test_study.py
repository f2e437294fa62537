"""respfit study on real Dask clusters: the tiny study (phantoms A and C at scale 0.35,
adaptive-ea and random-search with the fairness terms, two seeds, 80 evaluations)
on a LocalCluster, rerun, with a worker killed mid-study, on a scheduler and workers
started as separate processes, over TLS; and no process outlives a killed study.

(Phantom A at scale 0.25 does not prepare today: its ribs are under a voxel thick;
0.35 does.)
"""

from __future__ import annotations

import csv
import datetime
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from respfit.cli import main
from respfit.study import load_study, run_study

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]

TINY = """
name = "tiny"
seeds = 2
budget = 80
[stopping]
stagnation_generations = 4
[[patients]]
name = "A"
{A}
[[patients]]
name = "C"
{C}
[[optimizers]]
name = "adaptive-ea"
settings = {{ population_size = 20 }}
[[optimizers]]
name = "random-search"
settings = {{ batch_size = 20 }}
"""
PHANTOMS = {"A": 'phantom = { case = "A", scale = 0.35, seed = 0 }',
            "C": 'phantom = { case = "C", scale = 0.35, seed = 0 }'}
EXPECTED_IDS = [f"{p}__exhale__{o}__s{s}" for p in "AC" for o in ("adaptive-ea", "random-search") for s in (0, 1)]


def study_file(folder: Path, bundles: dict | None = None) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    patients = PHANTOMS if bundles is None else {k: f'bundle = "{v}"' for k, v in bundles.items()}
    path = folder / "tiny.toml"
    path.write_text(TINY.format(**patients))
    return path


def comparable(value):
    """A run file without what may differ between equal runs: times and bundle paths."""
    if isinstance(value, dict):
        return {k: comparable(v) for k, v in value.items() if not k.endswith("time_s") and k != "bundle"}
    if isinstance(value, list):
        return [comparable(v) for v in value]
    return value


def runs_of(directory: Path) -> dict:
    return {p.stem: comparable(json.loads(p.read_text())) for p in sorted((directory / "runs").glob("*.json"))}


def env() -> dict:
    e = dict(os.environ)
    e["PYTHONPATH"] = os.pathsep.join([str(ROOT), e.get("PYTHONPATH", "")])
    return e


@pytest.fixture(scope="module")
def baseline(tmp_path_factory):
    """The undisturbed tiny study, phantoms made and prepared on the cluster."""
    folder = tmp_path_factory.mktemp("baseline")
    result = run_study(study_file(folder), folder / "out", workers=2, progress_every_s=2.0)
    return result


@pytest.fixture(scope="module")
def bundles(baseline):
    return {p: baseline.directory / "patients" / p / "bundle" for p in "AC"}


def test_the_table_has_exactly_the_declared_rows(baseline):
    assert baseline.ran == 8 and baseline.skipped == 0 and baseline.workers == 2
    with open(baseline.runs_csv, newline="") as f:
        rows = list(csv.reader(f))
    header, body = rows[0], rows[1:]
    assert header[:8] == ["run_id", "patient", "state", "optimizer", "seed", "evaluations", "wall_time_s",
                          "stop_reason"]
    organs = json.loads((baseline.directory / "runs" / f"{EXPECTED_IDS[0]}.json").read_text())["objectives"]
    assert header[8:-1] == [c for o in organs for c in (f"identity_{o}_rms_mm", f"{o}_rms_mm", f"{o}_mean_mm",
                                                        f"{o}_hausdorff_mm", f"{o}_violated_fraction",
                                                        f"{o}_max_violation_mm")]
    assert header[-1] == "result"
    assert [r[0] for r in body] == EXPECTED_IDS
    for r in body:
        record = dict(zip(header, r))
        run = json.loads((baseline.directory / record["result"]).read_text())
        (one,) = run["runs"]
        assert int(record["evaluations"]) == one["evaluations"] and int(record["seed"]) == one["seed"]
        assert float(record[f"{organs[1]}_rms_mm"]) == one["best"][organs[1]]["rms_mm"]
        assert record["state"] == one["state"] == "exhale" and run["optimizer"]["name"] == record["optimizer"]
        for o in organs:  # the model's link violations at the best, from the run's record
            links = one["diagnostics_at_best"][o]
            assert float(record[f"{o}_violated_fraction"]) == links["violated_fraction"]
            assert float(record[f"{o}_max_violation_mm"]) == links["max_violation_mm"] >= 0
    assert not list((baseline.directory / "checkpoints").iterdir())
    assert baseline.report == baseline.directory / "report.html" and baseline.report.is_file()


def test_fairness_runs_use_their_reference_runs_terms(baseline):
    runs = baseline.directory / "runs"
    for p in "AC":
        for s in (0, 1):
            ea = json.loads((runs / f"{p}__exhale__adaptive-ea__s{s}.json").read_text())
            rs = json.loads((runs / f"{p}__exhale__random-search__s{s}.json").read_text())
            assert rs["budget"] == ea["runs"][0]["evaluations"]
            scal = rs["runs"][0]["problem"]["scalarization"]
            assert scal["kind"] == "weighted-sum" and scal["weights"] == ea["runs"][0]["weights_final"]


def test_a_rerun_does_no_work(baseline, caplog):
    before = {p: p.stat().st_mtime_ns for p in (baseline.directory / "runs").iterdir()}
    before[baseline.runs_csv] = baseline.runs_csv.stat().st_mtime_ns
    before[baseline.report] = baseline.report.stat().st_mtime_ns
    spec = load_study(baseline.directory.parent / "tiny.toml")
    again = run_study(spec, baseline.directory, resume=True)
    assert again.ran == 0 and again.skipped == 8 and again.workers == 0  # not even a cluster
    after = {p: p.stat().st_mtime_ns for p in (baseline.directory / "runs").iterdir()}
    after[baseline.runs_csv] = baseline.runs_csv.stat().st_mtime_ns
    after[baseline.report] = baseline.report.stat().st_mtime_ns
    assert after == before  # no run file, not even the table, written again


def test_a_rerun_completes_a_report_that_lacks_a_file(baseline):
    """E.g. a report drawn by an older respfit, before statistics_pooled.csv existed."""
    pooled = baseline.directory / "statistics_pooled.csv"
    kept = pooled.read_text()
    pooled.unlink()
    again = run_study(load_study(baseline.directory.parent / "tiny.toml"), baseline.directory, resume=True)
    assert again.ran == 0 and again.report == baseline.report and pooled.read_text() == kept


def test_a_worker_killed_mid_study_loses_and_duplicates_no_run(baseline, bundles, tmp_path):
    from distributed import Client, LocalCluster

    out = tmp_path / "out"
    path = study_file(tmp_path, bundles)
    with LocalCluster(n_workers=2, threads_per_worker=1, host="127.0.0.1", dashboard_address=None) as cluster, \
            Client(cluster) as client:
        box = {}
        thread = threading.Thread(target=lambda: box.update(result=run_study(path, out, scheduler=cluster.scheduler_address)))
        thread.start()
        killed = None
        deadline = time.time() + 120
        while killed is None and time.time() < deadline and thread.is_alive():
            busy = [w for w, keys in client.processing().items()
                    if any(str(k).startswith("respfit-run-") for k in keys)]
            started = list((out / "checkpoints").glob("*/fit.json.checkpoints/*.pkl")) if out.exists() else []
            if busy and started:  # a fit is under way and has written a checkpoint
                pid = client.run(os.getpid, workers=[busy[0]])[busy[0]]
                os.kill(pid, signal.SIGKILL)
                killed = pid
            time.sleep(0.2)
        thread.join(timeout=300)
    assert killed is not None, "no worker was caught running a fit"
    result = box["result"]
    assert [t.run_id for t in result.tasks] == EXPECTED_IDS
    assert runs_of(out) == runs_of(baseline.directory)
    with open(out / "runs.csv", newline="") as f:
        assert [r["run_id"] for r in csv.DictReader(f)] == EXPECTED_IDS


def _start(cmd: list[str], log: Path) -> subprocess.Popen:
    return subprocess.Popen(cmd, stdout=log.open("w"), stderr=subprocess.STDOUT, env=env(), start_new_session=True)


def _stop(procs) -> None:
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def _scheduler_and_workers(tmp_path: Path, tls: list[str] = (), workers: int = 2):
    """``dask scheduler`` and ``dask worker`` as separate processes, on 127.0.0.1."""
    dask = str(Path(sys.executable).with_name("dask"))
    sched_file = tmp_path / "scheduler.json"
    protocol = ["--protocol", "tls"] if tls else []
    procs = [_start([dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                     "--scheduler-file", str(sched_file), *protocol, *tls], tmp_path / "scheduler.log")]
    deadline = time.time() + 60
    while not sched_file.is_file() and time.time() < deadline:
        time.sleep(0.2)
    assert sched_file.is_file(), (tmp_path / "scheduler.log").read_text()
    for i in range(workers):
        procs.append(_start([dask, "worker", "--scheduler-file", str(sched_file), "--nthreads", "1",
                             "--nworkers", "1", "--host", "127.0.0.1", "--no-dashboard", *tls],
                            tmp_path / f"worker{i}.log"))
    return procs, sched_file


def test_a_separate_scheduler_and_workers_give_the_same_runs(baseline, bundles, tmp_path):
    procs, sched_file = _scheduler_and_workers(tmp_path)
    try:
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        result = run_study(study_file(tmp_path, bundles), tmp_path / "out", scheduler=address)
    finally:
        _stop(procs)
    assert result.workers == 2 and result.ran == 8
    assert runs_of(tmp_path / "out") == runs_of(baseline.directory)


def _certificates(folder: Path) -> dict:
    """A self-made CA and one certificate it signed for 127.0.0.1 / localhost (PEM files)."""
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    now = datetime.datetime.now(datetime.UTC)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "respfit test CA")])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
          .not_valid_after(now + datetime.timedelta(days=1))
          .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
          .sign(ca_key, hashes.SHA256()))
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "localhost")]))
            .issuer_name(ca_name).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=1))
            .add_extension(x509.SubjectAlternativeName([x509.DNSName("localhost"),
                                                        x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
                           critical=False)
            .sign(ca_key, hashes.SHA256()))
    files = {"ca": folder / "ca.pem", "cert": folder / "cert.pem", "key": folder / "key.pem"}
    files["ca"].write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    files["cert"].write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    files["key"].write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                               serialization.NoEncryption()))
    return files


def test_a_tls_cluster_with_self_made_certificates(baseline, bundles, tmp_path, capsys):
    c = _certificates(tmp_path)
    tls = ["--tls-ca-file", str(c["ca"]), "--tls-cert", str(c["cert"]), "--tls-key", str(c["key"])]
    procs, sched_file = _scheduler_and_workers(tmp_path, tls, workers=1)
    path = study_file(tmp_path, {"A": bundles["A"], "C": bundles["C"]})
    try:
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tls://127.0.0.1:")
        # without the certificates the cluster refuses us: a clear error, nothing run
        assert main(["study", str(path), "-o", str(tmp_path / "refused"), "--scheduler", address]) == 2
        assert "--scheduler" in capsys.readouterr().err
        assert main(["study", str(path), "-o", str(tmp_path / "out"), "--scheduler", address, "--no-report",
                     "--tls-ca-file", str(c["ca"]), "--tls-cert", str(c["cert"]), "--tls-key", str(c["key"])]) == 0
    finally:
        _stop(procs)
    assert runs_of(tmp_path / "out") == runs_of(baseline.directory)


def test_the_local_cluster_listens_on_loopback_only(tmp_path):
    import psutil

    from respfit.study.run import _client

    with _client(scheduler=None, workers=2, security=None) as client:
        pids = [os.getpid(), *client.run(os.getpid).values()]
        listening = [c.laddr for pid in pids for c in psutil.Process(pid).net_connections(kind="inet")
                     if c.status == psutil.CONN_LISTEN]
        assert client.dashboard_link.startswith("http://127.0.0.1:")
    assert len(listening) >= 3  # scheduler, dashboard, workers
    assert {a.ip for a in listening} == {"127.0.0.1"}


def test_no_process_survives_a_killed_study(bundles, tmp_path):
    import psutil

    path = study_file(tmp_path, bundles)
    proc = subprocess.Popen([sys.executable, "-m", "respfit", "study", str(path), "-o", str(tmp_path / "out"),
                             "--workers", "2"], env=env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    family = []
    while time.time() < deadline:
        family = psutil.Process(proc.pid).children(recursive=True)
        if len(list((tmp_path / "out" / "checkpoints").glob("*"))) if (tmp_path / "out").exists() else False:
            break  # fits are running in the workers
        time.sleep(0.2)
    family = psutil.Process(proc.pid).children(recursive=True)
    assert len(family) >= 2, family
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    _gone, alive = psutil.wait_procs(family, timeout=20)
    assert not alive, [p.cmdline() for p in alive]


LABELLED = """
name = "labelled"
seeds = 1
budget = 60
[[patients]]
name = "A"
bundle = "{bundle}"
[[optimizers]]
name = "adaptive-ea"
label = "ea-population"
settings = {{ population_size = 20 }}
[[optimizers]]
name = "adaptive-ea"
label = "ea-rank"
settings = {{ population_size = 20, stress_reference = "rank" }}
"""


def test_one_optimiser_under_two_labels_runs_as_two_methods(bundles, tmp_path):
    path = tmp_path / "labelled.toml"
    path.write_text(LABELLED.format(bundle=bundles["A"]))
    result = run_study(path, tmp_path / "out", workers=1)
    assert [t.run_id for t in result.tasks] == ["A__exhale__ea-population__s0", "A__exhale__ea-rank__s0"]
    with open(result.runs_csv, newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["optimizer"] for r in rows] == ["ea-population", "ea-rank"]
    files = [json.loads((result.directory / r["result"]).read_text()) for r in rows]
    assert [f["optimizer"]["name"] for f in files] == ["adaptive-ea", "adaptive-ea"]
    assert [f["optimizer"]["settings"]["stress_reference"] for f in files] == ["population", "rank"]
    page = result.report.read_text()
    assert "Adaptive method(s) (optimiser class declares adaptive fitness): ea-population, ea-rank." in page
    assert (result.directory / "figures" / "sigma_A.png").is_file() and "Mutation spread" in page
    assert "The model at the best parameters" in page
