"""diagnostics.py in isolation, on a fake clock: counts, rates, the level rules."""

from stereowide_ros.ros.diagnostics import ERROR, OK, WARN, HealthMonitor, diagnostic_array


class Clock:
    t = 100.0

    def __call__(self):
        return self.t


def test_levels_and_counts():
    c = Clock()
    m = HealthMonitor(stall_s=2.0, clock=c)
    r = m.report()
    assert r.level == OK and r.message == "waiting for images"
    for i in range(10):  # 10 Hz pairs, all published
        c.t += 0.1
        m.image("left"), m.image("right")
        m.output("disparity", model_s=0.02, latency_s=0.05)
    r = m.report(unmatched=3, info={"device": "cpu"})
    assert r.level == OK and r.message.startswith("publishing at")
    assert abs(float(r.value("output rate (Hz)")) - 10.0) < 0.1  # 10 in the 1 s since the start
    assert r.value("left images received") == "10" and r.value("disparity published") == "10"
    assert r.value("model time (ms)") == "20.0" and r.value("latency mean (ms)") == "50.0"
    assert r.value("dropped unmatched images") == "3" and r.value("device") == "cpu"
    # images keep arriving, nothing is published: WARN once stall_s has passed
    for i in range(15):
        c.t += 0.2
        m.image("left")
    r = m.report()
    assert r.level == WARN and "no disparity was published" in r.message
    # rejected pairs only: ERROR
    for i in range(5):
        c.t += 0.2
        m.image("left"), m.image("right")
        m.reject("unsupported encoding")
    r = m.report()
    assert r.level == ERROR and "5 x unsupported encoding" in r.message
    assert r.value("rejected: unsupported encoding") == "5" and r.value("rejected pairs") == "5"
    # a published pair among the rejections: no longer "every pair"
    m.output("disparity")
    assert m.report().level == OK
    # silence: idle is OK
    c.t += 10
    r = m.report()
    assert r.level == OK and r.message.startswith("idle")


def test_rates_over_the_window():
    c = Clock()
    m = HealthMonitor(stall_s=1.0, clock=c)
    for i in range(50):  # 10 Hz for 5 s
        c.t += 0.1
        m.image("left")
        m.output("disparity")
    r = m.report()
    assert abs(float(r.value("left input rate (Hz)")) - 10.0) < 0.3
    assert abs(float(r.value("output rate (Hz)")) - 10.0) < 0.3
    c.t += 2.5  # half the window later: half the rate
    assert abs(float(m.report().value("output rate (Hz)")) - 5.0) < 0.3


def test_message():
    c = Clock()
    m = HealthMonitor(clock=c)
    m.stale_pair(2)
    m.reject_info()
    from builtin_interfaces.msg import Time

    arr = diagnostic_array(m.report(), "/ns/stereowide: disparity", "cpu", Time(sec=3))
    st = arr.status[0]
    assert (
        st.level == b"\x00" and st.name == "/ns/stereowide: disparity" and st.hardware_id == "cpu"
    )
    kv = {k.key: k.value for k in st.values}
    assert (
        kv["dropped stale pairs"] == "2"
        and kv["rejected camera_info"] == "1"
        and arr.header.stamp.sec == 3
    )


def test_each_output_has_its_rate():
    """points_every_n 5 at 10 Hz: points at 2 Hz beside 10 Hz disparity and depth; confidence
    off: 0 Hz."""
    c = Clock()
    m = HealthMonitor(stall_s=2.0, clock=c)
    for i in range(20):
        c.t += 0.1
        m.output("disparity")
        m.output("depth")
        if i % 5 == 0:
            m.output("points")
    r = m.report()
    assert abs(float(r.value("output rate (Hz)")) - 10.0) < 0.1
    assert abs(float(r.value("depth rate (Hz)")) - 10.0) < 0.1
    assert abs(float(r.value("points rate (Hz)")) - 2.0) < 0.1
    assert r.value("confidence rate (Hz)") == "0.00" and r.value("confidence published") == "0"
    assert r.value("points published") == "4" and r.value("depth published") == "20"
