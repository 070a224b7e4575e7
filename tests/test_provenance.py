from pathlib import Path

from forgetting_bench.provenance import cpu_model, system_info


def test_cpu_model_reads_the_model_name(tmp_path: Path) -> None:
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text(
        "processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC 9654 96-Core\n"
        "processor\t: 1\nmodel name\t: AMD EPYC 9654 96-Core\n"
    )
    assert cpu_model(cpuinfo) == "AMD EPYC 9654 96-Core"


def test_cpu_model_without_cpuinfo_falls_back_to_platform(tmp_path: Path) -> None:
    import platform

    assert cpu_model(tmp_path / "missing") == (platform.processor() or platform.machine())


def test_system_info_records_the_cpu_and_its_cores() -> None:
    import os

    info = system_info()
    assert info["cpus"] == os.cpu_count()
    assert isinstance(info["cpu"], str) and info["cpu"]
