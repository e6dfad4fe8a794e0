# The Python half of marvin's bridge to libsumo. Every per-step exchange is one call into this
# module, so the Rust side pays for one interpreter crossing per step instead of one per vehicle.
import os
import sys
import time

ls = None
_subscribed = set()


def init(site, sumo_home):
    global ls
    os.environ["SUMO_HOME"] = sumo_home
    if site not in sys.path:
        sys.path.insert(0, site)
    import libsumo

    ls = libsumo
    return (libsumo.__version__, libsumo.getVersion()[1], sys.version.split()[0], libsumo.__file__)


def start(args):
    _subscribed.clear()
    ls.start(list(args))


def close():
    _subscribed.clear()
    try:
        ls.close()
    except Exception:
        # Closing twice (after SUMO aborted itself) is not an error worth reporting.
        pass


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
