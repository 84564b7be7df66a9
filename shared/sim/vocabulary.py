"""The object vocabulary of generated worlds (`shared/sim/generate.py`): indoor classes, each with
its size range, shape and several paraphrased queries that do not repeat the class name, so a
query has to find its class by meaning (as against a vision-language model).

Shipped as data so that a world generated today is generated the same tomorrow: editing an entry
changes every world drawn from it (tests/test_generate.py pins a few worlds' digests).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ClassEntry:
    """One class: its name (what the oracle embeds), the extent ranges (metres, x y z), the
    footprint shape, the height its base stands at (0 on the floor), and the paraphrases a user
    asks for it with."""

    name: str
    size_min_m: tuple[float, float, float]
    size_max_m: tuple[float, float, float]
    shape: str
    queries: tuple[str, ...]
    base_z_m: float = 0.0
    transient: bool = False
    """Something that passes through a room (a person, a cart): drawn for transients only."""


def _e(name: str, lo: tuple[float, float, float], hi: tuple[float, float, float], shape: str,
       *queries: str, base_z_m: float = 0.0, transient: bool = False) -> ClassEntry:
    return ClassEntry(name, lo, hi, shape, tuple(queries), base_z_m, transient)


B, C = "box", "cylinder"

VOCABULARY: tuple[ClassEntry, ...] = (
    _e("chair", (0.45, 0.45, 0.8), (0.6, 0.6, 1.0), B, "a seat", "a chair to sit on",
       "an office chair"),
    _e("table", (1.0, 0.6, 0.7), (1.8, 1.0, 0.8), B, "a dining table", "a kitchen table",
       "a big table"),
    _e("sofa", (0.8, 1.6, 0.7), (1.0, 2.2, 0.9), B, "a couch", "a sofa to relax on",
       "a comfy couch"),
    _e("bed", (1.4, 1.9, 0.5), (1.8, 2.1, 0.7), B, "a mattress", "a double bed",
       "a bed to sleep in"),
    _e("bookshelf", (1.0, 0.3, 1.5), (1.8, 0.4, 2.0), B, "shelves full of books", "a bookcase",
       "a shelf for books"),
    _e("cabinet", (0.5, 0.5, 1.0), (0.9, 1.1, 1.4), B, "a filing cabinet", "a cupboard",
       "a storage cabinet"),
    _e("plant", (0.4, 0.4, 0.8), (0.6, 0.6, 1.4), C, "a potted plant", "a houseplant",
       "a plant in a pot"),
    _e("lamp", (0.25, 0.25, 1.3), (0.35, 0.35, 1.8), C, "a floor lamp", "a light",
       "a standing lamp"),
    _e("trash can", (0.3, 0.3, 0.4), (0.45, 0.45, 0.7), C, "a garbage bin", "a waste basket",
       "a rubbish bin"),
    _e("refrigerator", (0.7, 0.7, 1.7), (0.9, 0.8, 2.0), B, "a fridge",
       "where the cold food is kept", "a freezer"),
    _e("washing machine", (0.6, 0.6, 0.85), (0.65, 0.65, 0.9), B, "a washer", "a laundry machine",
       "something to clean clothes in"),
    _e("oven", (0.6, 0.6, 0.85), (0.75, 0.65, 0.9), B, "a stove", "a cooker", "somewhere to bake"),
    _e("piano", (1.4, 0.6, 1.1), (1.6, 0.7, 1.3), B, "a keyboard instrument", "an upright piano",
       "a grand piano"),
    _e("television", (1.0, 0.1, 0.6), (1.4, 0.15, 0.8), B, "a tv", "a flat screen tv", "a tv set",
       base_z_m=0.5),
    _e("monitor", (0.5, 0.12, 0.3), (0.7, 0.2, 0.45), B, "a computer screen", "a display",
       "a pc monitor", base_z_m=0.75),
    _e("printer", (0.5, 0.4, 0.4), (0.7, 0.6, 0.6), B, "a machine that prints paper",
       "a laser printer", "an inkjet printer"),
    _e("desk lamp", (0.2, 0.2, 0.4), (0.3, 0.3, 0.5), C, "a small desk lamp",
       "an adjustable desk lamp", "a lamp on the desk", base_z_m=0.75),
    _e("armchair", (0.8, 0.8, 0.9), (1.0, 1.0, 1.1), B, "a big armchair",
       "an upholstered armchair"),
    _e("stool", (0.35, 0.35, 0.5), (0.45, 0.45, 0.8), C, "a bar stool", "a tall stool",
       "a wooden stool"),
    _e("bench", (1.2, 0.4, 0.45), (1.8, 0.5, 0.5), B, "a long bench", "a wooden bench",
       "a park bench"),
    _e("wardrobe", (1.0, 0.6, 1.8), (1.6, 0.7, 2.2), B, "a closet", "a wardrobe for clothes",
       "a big wardrobe"),
    _e("dresser", (1.0, 0.5, 0.8), (1.4, 0.6, 1.1), B, "a bedroom dresser",
       "a dresser with drawers"),
    _e("nightstand", (0.4, 0.4, 0.5), (0.5, 0.5, 0.65), B, "a bedside table",
       "a nightstand by the bed", "a night stand"),
    _e("coffee table", (0.9, 0.5, 0.4), (1.2, 0.7, 0.5), B, "a coffee table",
       "a small coffee table", "a living room coffee table"),
    _e("fish tank", (0.8, 0.4, 0.5), (1.2, 0.5, 0.6), B, "an aquarium", "a tank with fish",
       "a glass tank of water", base_z_m=0.6),
    _e("bicycle", (1.6, 0.4, 1.0), (1.8, 0.5, 1.1), B, "a bike", "a cycle with two wheels",
       "a road bicycle"),
    _e("motorcycle", (1.9, 0.7, 1.1), (2.2, 0.8, 1.3), B, "a motorbike", "a scooter",
       "a motor bike"),
    _e("box", (0.4, 0.4, 0.3), (0.7, 0.7, 0.6), B, "a cardboard box", "a shipping box",
       "a moving box"),
    _e("pallet", (1.0, 1.2, 0.15), (1.1, 1.2, 0.2), B, "a wooden pallet", "a shipping pallet",
       "a loading pallet"),
    _e("barrel", (0.55, 0.55, 0.85), (0.6, 0.6, 0.95), C, "a wooden barrel", "a wine barrel",
       "a big barrel"),
    _e("crate", (0.6, 0.6, 0.5), (0.9, 0.9, 0.8), B, "a wooden crate", "a packing crate",
       "a shipping crate"),
    _e("shelving rack", (1.8, 0.6, 1.8), (2.4, 0.8, 2.2), B, "storage shelving",
       "industrial shelving", "storage racks"),
    _e("forklift", (1.2, 2.2, 2.0), (1.3, 2.6, 2.2), B, "a fork lift truck", "a lift truck",
       "a forklift truck"),
    _e("ladder", (0.5, 0.1, 1.8), (0.6, 0.15, 2.2), B, "a step ladder", "something to climb",
       "a stepladder"),
    _e("toolbox", (0.5, 0.25, 0.3), (0.7, 0.35, 0.4), B, "a tool chest", "a box of tools",
       "a tool kit"),
    _e("workbench", (1.5, 0.7, 0.9), (2.0, 0.8, 1.0), B, "a workbench", "a workshop workbench",
       "a sturdy workbench"),
    _e("fire extinguisher", (0.18, 0.18, 0.5), (0.22, 0.22, 0.6), C, "an extinguisher",
       "something to put out fires", "a red fire extinguisher"),
    _e("water cooler", (0.35, 0.35, 1.0), (0.4, 0.4, 1.2), C, "a water dispenser",
       "a drinking water cooler", "where to get a cup of water"),
    _e("vending machine", (0.9, 0.8, 1.8), (1.0, 0.9, 1.9), B, "a snack machine",
       "a drinks machine", "a soda machine"),
    _e("photocopier", (0.8, 0.7, 1.0), (1.0, 0.8, 1.2), B, "a photocopy machine",
       "a photocopier for documents", "an office photocopier"),
    _e("whiteboard", (1.5, 0.1, 1.0), (2.0, 0.15, 1.2), B, "a white board", "a marker board",
       "a dry erase board", base_z_m=0.6),
    _e("locker", (0.4, 0.5, 1.8), (0.6, 0.5, 1.9), B, "a metal locker", "a gym locker",
       "a storage locker"),
    _e("safe", (0.5, 0.5, 0.6), (0.6, 0.6, 0.8), B, "a steel safe", "a safe for valuables",
       "a locked safe"),
    _e("server rack", (0.6, 1.0, 1.9), (0.7, 1.1, 2.1), B, "a rack of servers", "a computer rack",
       "a data center rack"),
    _e("treadmill", (0.8, 1.8, 1.3), (0.9, 2.0, 1.5), B, "a treadmill for jogging",
       "a running treadmill", "a gym treadmill"),
    _e("exercise bike", (0.6, 1.2, 1.2), (0.7, 1.3, 1.4), B, "a stationary bike", "a fitness bike",
       "an indoor exercise bicycle"),
    _e("dumbbell rack", (1.2, 0.5, 0.8), (1.5, 0.6, 0.9), B, "free weights", "a weight rack",
       "a rack of weights"),
    _e("drum kit", (1.3, 1.2, 1.0), (1.5, 1.3, 1.2), B, "a drum set", "percussion drums",
       "a set of drums"),
    _e("guitar", (0.4, 0.15, 1.0), (0.45, 0.2, 1.1), B, "an acoustic guitar", "a six string",
       "an electric guitar"),
    _e("globe", (0.4, 0.4, 0.9), (0.5, 0.5, 1.1), C, "a world globe", "a spinning globe",
       "a globe of the earth"),
    _e("clock", (0.4, 0.3, 1.8), (0.5, 0.4, 2.0), B, "a grandfather clock", "a tall clock",
       "something that tells the time"),
    _e("vase", (0.25, 0.25, 0.5), (0.35, 0.35, 0.8), C, "a flower vase", "a vase of flowers",
       "a ceramic vase"),
    _e("statue", (0.5, 0.5, 1.4), (0.7, 0.7, 1.8), C, "a sculpture", "a marble statue",
       "a stone statue"),
    _e("suitcase", (0.45, 0.3, 0.7), (0.5, 0.3, 0.8), B, "luggage", "a travel bag",
       "a rolling suitcase"),
    _e("stroller", (0.6, 0.9, 1.0), (0.65, 1.0, 1.1), B, "a baby stroller",
       "a stroller for a baby"),
    _e("crib", (0.7, 1.3, 0.9), (0.8, 1.4, 1.0), B, "a baby cot", "a crib for an infant",
       "a baby crib"),
    _e("dog bed", (0.7, 0.6, 0.2), (0.9, 0.8, 0.3), B, "a pet bed", "a bed for the dog",
       "a dog's bed"),
    _e("radiator", (0.8, 0.12, 0.6), (1.2, 0.15, 0.7), B, "a wall radiator", "a heating radiator",
       "a cast iron radiator"),
    _e("air conditioner", (0.5, 0.4, 1.6), (0.6, 0.5, 1.8), B, "an ac unit", "air conditioning",
       "a portable air con"),
    _e("speaker", (0.3, 0.3, 0.9), (0.4, 0.35, 1.2), B, "a loudspeaker", "a hifi speaker",
       "a sound system"),
    _e("pool table", (1.3, 2.4, 0.8), (1.4, 2.6, 0.85), B, "a billiards table", "a snooker table",
       "a billiard table"),
    _e("ping pong table", (1.5, 2.7, 0.76), (1.5, 2.7, 0.76), B, "a ping pong table",
       "a table tennis table for ping pong", "a pingpong table"),
    _e("sink", (0.6, 0.5, 0.9), (0.8, 0.6, 0.95), B, "a wash basin", "a kitchen sink", "a basin"),
    _e("toilet", (0.4, 0.7, 0.75), (0.45, 0.75, 0.8), B, "a lavatory", "a toilet seat",
       "a flush toilet"),
    _e("bathtub", (0.7, 1.6, 0.55), (0.8, 1.8, 0.6), B, "a bath", "a tub", "a bath tub"),
    _e("microwave", (0.5, 0.35, 0.3), (0.55, 0.4, 0.35), B, "a microwave oven",
       "a microwave to warm food", "a countertop microwave", base_z_m=0.9),
    _e("dishwasher", (0.6, 0.6, 0.85), (0.6, 0.6, 0.85), B, "a dish washer",
       "a dishwashing machine", "a kitchen dishwasher"),
    _e("umbrella stand", (0.25, 0.25, 0.6), (0.3, 0.3, 0.7), C, "a stand for umbrellas",
       "an umbrella holder", "a brolly stand"),
    _e("coat rack", (0.5, 0.5, 1.7), (0.6, 0.6, 1.9), C, "a coat stand", "somewhere to hang coats",
       "a rack for coats"),
    _e("person", (0.45, 0.45, 1.6), (0.5, 0.5, 1.85), C, "a person", "a human", "someone standing",
       transient=True),
    _e("cart", (0.6, 1.0, 0.9), (0.7, 1.2, 1.0), B, "a trolley", "a shopping cart", "a hand cart",
       transient=True),
    _e("dog", (0.3, 0.8, 0.5), (0.35, 0.9, 0.6), B, "a dog", "a puppy", "a pet dog",
       transient=True),
    _e("delivery robot", (0.5, 0.6, 0.6), (0.6, 0.7, 0.7), B, "a delivery robot", "a small robot",
       "an autonomous robot", transient=True),
)
"""Every class a generated world draws from; `transient` ones only pass through."""


def by_name() -> dict[str, ClassEntry]:
    """The vocabulary keyed by class name."""
    return {entry.name: entry for entry in VOCABULARY}
