"""Fuzzing CSV recordings through the command line: cut, shuffled, NaN, garbage bytes, mixed rates.

Every outcome is a run that ends with exit 0, or an error naming the file or node (exit 1 or 2); a run
of damaged data that ends with exit 0 must say so (a counter or a warning in the summary): never
another exception, a hang, or a silently different result.
"""

from hypothesis import given, strategies as st

from fusionkit.cli import main

GRAPH = """\
nodes:
  imu:
    plugin: csv
    params:
      path: imu.csv
      policy: {policy}
      columns: {{t: time, gyro: [gx, gy, gz], accel: [ax, ay, az], mag: [mx, my, mz], gps: [vn, ve, vd]}}
  mekf: {{plugin: mekf, inputs: {{gyro: imu.gyro, accel: imu.accel, mag: imu.mag}}}}
  course: {{plugin: gps_course, inputs: {{gps: imu.gps}}}}
"""
HEADER = "time,gx,gy,gz,ax,ay,az,mx,my,mz,vn,ve,vd"
# characters that can never turn a number into another valid number (no digits, signs, dots, e, nan, inf)
GARBAGE = st.sampled_from(list("xyzQ#;\"'/\\|") + ["\x00", "\xff", "\u2028", "\x7f", "\r"])


def clean_rows(n: int, mag_every: int, gps_every: int) -> list[str]:
    rows = []
    for k in range(n):
        mag = "20.0,0.5,40.0" if k % mag_every == 0 else ",,"
        gps = "5.0,0.1,0.0" if k % gps_every == 0 else ",,"
        rows.append(f"{k * 0.02:.2f},0.01,-0.02,0.005,0.1,0.0,-9.8,{mag},{gps}")
    return rows


@st.composite
def damaged(draw):
    n = draw(st.integers(5, 120))
    rows = clean_rows(n, draw(st.sampled_from([1, 2, 5])), draw(st.sampled_from([1, 10, 50])))
    # cut while it was written: the rows before the cut are whole, the last one is partial (no line end)
    tail = ""
    if draw(st.booleans()):
        keep = draw(st.integers(1, n - 1))
        tail = rows[keep][: draw(st.integers(1, len(rows[keep]) - 1))]
        rows = rows[:keep]
    damage = ["cut"] if tail else []
    for _ in range(draw(st.integers(0, 3))):
        op = draw(st.sampled_from(["nan", "shuffle", "garbage", "huge", "short", "backward"]))
        i = draw(st.integers(0, len(rows) - 1))
        cells = rows[i].split(",")
        if op in ("nan", "huge", "short") and len(cells) < 7:
            continue  # already cut short
        if op == "nan":
            cells[draw(st.integers(1, 6))] = draw(st.sampled_from(["nan", "NaN", "inf", "-inf"]))
        elif op == "huge":
            cells[draw(st.integers(1, 6))] = draw(st.sampled_from(["1e300", "-1e200", "1e308"]))
        elif op == "garbage":
            j = draw(st.integers(0, len(cells) - 1))
            pos = draw(st.integers(0, len(cells[j])))
            cells[j] = cells[j][:pos] + draw(GARBAGE) + cells[j][pos:]
        elif op == "short":
            cells = cells[: draw(st.integers(1, len(cells) - 1))]
        elif op == "backward" and i > 0:
            cells[0] = f"{float(rows[0].split(',')[0]) - draw(st.floats(0.001, 100)):.3f}"
        elif op == "shuffle":
            order = draw(st.permutations(range(len(rows))))
            if list(order) != sorted(order):
                rows = [rows[k] for k in order]
                damage.append(op)
            continue
        new = ",".join(cells)
        if new != rows[i]:
            rows[i] = new
            damage.append(op)
    text = HEADER + "\n" + "\n".join(rows) + "\n" + tail
    return text, damage


def run(folder, text, policy, capsys):
    (folder / "imu.csv").write_bytes(text.encode("utf-8", "surrogatepass"))
    (folder / "g.yaml").write_text(GRAPH.format(policy=policy))
    code = main(["run", str(folder / "g.yaml"), "--no-log", "-q"])
    out, err = capsys.readouterr()
    return code, out, err


@given(case=damaged(), policy=st.sampled_from(["drop", "hold", "fail"]))
def test_damaged_csv(tmp_path_factory, capsys, case, policy):
    text, damage = case
    code, out, err = run(tmp_path_factory.mktemp("c"), text, policy, capsys)
    assert code in (0, 1, 2), (code, err)
    assert "Traceback" not in err and "unexpected" not in err, err
    if code:
        assert err.startswith("fusionkit: error: ") and ("imu.csv" in err or "node 'imu'" in err), err
        return
    said = "warning:" in out or any(k in out for k in (".nan", ".non_increasing", ".implausible", "skipped"))
    if damage and set(damage) - {"shuffle"}:  # a shuffle of rows with equal content can change nothing
        assert said, (damage, out)
    if not damage:
        assert "warning:" not in out, out


@given(data=st.binary(min_size=1, max_size=300), header=st.booleans())
def test_random_bytes_as_csv(tmp_path_factory, capsys, data, header):
    folder = tmp_path_factory.mktemp("r")
    (folder / "imu.csv").write_bytes((HEADER.encode() + b"\n" if header else b"") + data)
    (folder / "g.yaml").write_text(GRAPH.format(policy="drop"))
    code = main(["run", str(folder / "g.yaml"), "--no-log", "-q"])
    out, err = capsys.readouterr()
    assert code in (0, 1, 2) and "Traceback" not in err and "unexpected" not in err, err
    if code:
        assert "imu.csv" in err or "node 'imu'" in err, err
