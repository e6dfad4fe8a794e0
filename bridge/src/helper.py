# The Python half of marvin's bridge to libsumo. Every per-step exchange is one call into this
# module, so the Rust side pays for one interpreter crossing per step instead of one per vehicle.
import os
import site as _site
import sys
import time

ls = None
_subscribed = set()
_started = False


def init(site, sumo_home):
    global ls
    # marvin's main sets SUMO_HOME (and PROJ_LIB/PROJ_DATA) before any thread exists
    # (Install::environment), so normally nothing is written here: setting the environment while
    # other threads run is unsafe in C. A library caller that did not is still given the pinned
    # SUMO rather than whatever SUMO_HOME points at.
    if os.environ.get("SUMO_HOME") != sumo_home:
        os.environ["SUMO_HOME"] = sumo_home
    # addsitedir also reads the venv's .pth files; its entries go first, so that the venv's
    # packages win over any of the same name in the interpreter's own site-packages.
    before = list(sys.path)
    _site.addsitedir(site)
    added = [p for p in sys.path if p not in before]
    sys.path[:] = added + before
    import libsumo

    ls = libsumo
    return (libsumo.__version__, libsumo.getVersion()[1], sys.version.split()[0], libsumo.__file__)


def start(args):
    global _started
    _subscribed.clear()
    try:
        ls.start(list(args))
    except Exception:
        # A start that failed half-way may hold SUMO's state: release it before reporting.
        try:
            ls.close()
        except Exception:
            pass
        raise
    _started = True


def close():
    # Only a started simulation is closed, once; what closing it raises is reported.
    global _started
    _subscribed.clear()
    if not _started:
        return
    _started = False
    ls.close()


def subscribe(vid):
    ls.vehicle.subscribe(vid, [ls.constants.VAR_ROAD_ID, ls.constants.VAR_ROUTE_INDEX])
    _subscribed.add(vid)


def step(ids, mode):
    t0 = time.perf_counter()
    ls.simulationStep()
    t1 = time.perf_counter()
    sim = ls.simulation
    out = []
    if mode == 1:
        subs = ls.vehicle.getAllSubscriptionResults()
        road, idx = ls.constants.VAR_ROAD_ID, ls.constants.VAR_ROUTE_INDEX
        for v in ids:
            r = subs.get(v)
            out.append(None if r is None else (r[road], r[idx]))
    else:
        veh = ls.vehicle
        for v in ids:
            try:
                out.append((veh.getRoadID(v), veh.getRouteIndex(v)))
            except ls.TraCIException:
                out.append(None)
    return (
        sim.getTime(),
        t1 - t0,
        out,
        sim.getDepartedIDList(),
        sim.getArrivedIDList(),
        sim.getStartingTeleportIDList(),
        sim.getEndingTeleportIDList(),
        sim.getCollidingVehiclesIDList(),
        sim.getMinExpectedNumber(),
        sim.getLoadedNumber(),
    )


def add(vid, route_id, edges, vtype, depart):
    ls.route.add(route_id, list(edges))
    ls.vehicle.add(vid, route_id, typeID=vtype, depart=depart, departLane="best", departPos="base", departSpeed="0")


def add_type(type_id, color):
    ls.vehicletype.copy("DEFAULT_VEHTYPE", type_id)
    ls.vehicletype.setColor(type_id, tuple(color))
