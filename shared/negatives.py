"""Negative phrases: a shipped list of common things that a query and its target are both
classified into, so that "nothing like it was seen" can be told from "here it is".

Asked for a class that is not in the room, the best place is a near class that is (an oven
asked, a fridge found): its score and confidence are a present class's. What differs is what
the place holds. `agreement` measures it at the target's cell direction d (the unit composed
vector, `scoring.cell_directions`), in the spirit of LERF's canonical phrases and of zero-shot
classification with background classes: the query q and the cell d are each classified into
the phrases p_i of `NEGATIVE_PHRASES` by a softmax of their centred cosines,

    a_i = softmax_i(c(q - m, p_i - m) / T),   b_i = softmax_i(c(d - m, p_i - m) / T),

m the mean of the unit phrase embeddings, T = `AGREEMENT_TEMPERATURE`, and the agreement is
ln(sum_i a_i b_i): the log-probability that the two draw the same phrase. It is high when the
query and the cell land on the same common thing ("where the cold food is kept" and a fridge's
cell both on "a refrigerator"), low when they land on different ones ("an oven" on "an oven" and
"a stove", the fridge's cell on "a refrigerator"). It is the third feature of the target
calibration (`shared/calibration.py`) beside score and confidence.

Centring: a sentence encoder puts every short "a <thing>" phrase 0.3-0.5 from every other, so
a question about nothing in the list ("a unicorn") spreads its distribution over every phrase,
the wall's included, and agrees with a wall cell as much as a near class does; taking the
phrases' common direction out first makes that spread flat (README: "Absent things").

Chosen on `train` over the softmax relevancy of LERF, exp(c(q,d)/T) / (exp(c(q,d)/T) +
sum_i exp(c(p_i,d)/T)) over the phrases that are not near-synonyms of the query: a paraphrase
("where the cold food is kept") has a low cosine with its own class, so a relevancy that asks
the query to beat the phrases at d loses to the class's name; asking whether both fall on the
same phrase does not need the query to be the best description, only to mean the same thing.

The list is general (common indoor and outdoor things, structure, people and animals, a few
catch-alls such as LERF's "things" and "stuff"), written for this purpose and not drawn from
the simulator's vocabulary (`shared/sim/vocabulary.py`); README says how much of it names the
simulator's classes and what the figures are without those phrases. Whoever embeds texts (the
query service, through an encoder; the evaluation, with the oracle's text model) embeds the
list once, with the model that embeds the queries.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

AGREEMENT_TEMPERATURE = 0.05
"""T of both softmaxes over the phrases (centred cosines; chosen on train)."""
AGREEMENT_FLOOR = 1e-12
"""sum_i a_i b_i is floored here before its log (it underflows where the two disagree)."""

NEGATIVE_PHRASES: tuple[str, ...] = (
    "an object", "things", "stuff", "a texture", "a surface", "the floor", "a wall", "the ceiling",
    "a door", "a doorway", "a window", "a curtain", "a blind", "stairs", "a staircase",
    "a handrail", "a column", "a beam", "a corner of a room", "a hallway", "a corridor",
    "a carpet", "a rug", "a doormat", "floor tiles", "a wooden floor", "a concrete floor",
    "a skirting board", "a light switch", "a power socket", "a ceiling light", "a light bulb",
    "a chandelier", "a ceiling fan", "a vent", "a pipe", "a cable", "an extension cord",
    "a smoke detector", "a thermostat", "a heater", "a fireplace", "a chimney", "a chair",
    "a table", "a desk", "a sofa", "a bed", "a mattress", "a pillow", "a blanket", "a cushion",
    "a bookshelf", "a shelf", "a cabinet", "a cupboard", "a drawer", "a chest of drawers",
    "a wardrobe", "a closet", "a stool", "a bench", "an armchair", "a rocking chair", "a bean bag",
    "an ottoman", "a footrest", "a coffee table", "a side table", "a dining table", "a nightstand",
    "a headboard", "a bunk bed", "a crib", "a high chair", "a lamp", "a desk lamp", "a floor lamp",
    "a candle", "a mirror", "a picture frame", "a painting", "a poster", "a photograph",
    "a wall clock", "a clock", "a calendar", "a vase", "a flower pot", "a plant", "a potted plant",
    "flowers", "a cactus", "a statue", "a sculpture", "a trophy", "a basket", "a box",
    "a cardboard box", "a crate", "a bag", "a backpack", "a handbag", "a suitcase", "a shoe",
    "shoes", "a boot", "a coat", "a jacket", "a hat", "clothes", "a towel", "a coat hanger",
    "a coat rack", "a hook", "an umbrella", "a television", "a remote control", "a computer",
    "a laptop", "a monitor", "a keyboard", "a computer mouse", "a printer", "a scanner",
    "a router", "a phone", "a smartphone", "a tablet", "a speaker", "headphones", "a radio",
    "a camera", "a projector", "a screen", "a game console", "a charger", "a battery",
    "a refrigerator", "a freezer", "an oven", "a stove", "a microwave", "a toaster", "a kettle",
    "a coffee machine", "a blender", "a dishwasher", "a sink", "a faucet", "a kitchen counter",
    "a kitchen island", "a cutting board", "a knife", "a fork", "a spoon", "a plate", "a bowl",
    "a cup", "a mug", "a glass", "a bottle", "a wine bottle", "a jar", "a pot", "a pan",
    "a frying pan", "a tray", "a lunch box", "food", "fruit", "an apple", "a banana", "bread",
    "a cake", "a pizza", "a sandwich", "a dining chair", "a trash can", "a recycling bin",
    "a bucket", "a mop", "a broom", "a vacuum cleaner", "a dustpan", "a sponge",
    "a washing machine", "a dryer", "an ironing board", "an iron", "a laundry basket", "a toilet",
    "a bathtub", "a shower", "a bath mat", "a toothbrush", "soap", "a toilet paper roll",
    "a hair dryer", "a towel rail", "a medicine cabinet", "a book", "books", "a magazine",
    "a newspaper", "a notebook", "paper", "a pen", "a pencil", "scissors", "a stapler", "a folder",
    "a binder", "an envelope", "a whiteboard", "a blackboard", "a noticeboard", "a filing cabinet",
    "an office chair", "a photocopier", "a water dispenser", "a vending machine", "a locker",
    "a safe", "a cash register", "a counter", "a reception desk", "a shopping cart", "a trolley",
    "a pallet", "a forklift", "a ladder", "a toolbox", "a hammer", "a screwdriver", "a wrench",
    "a drill", "a saw", "a workbench", "a shelving unit", "a rack", "a barrel", "a tank",
    "a generator", "a machine", "an engine", "a conveyor belt", "a fire extinguisher",
    "a fire alarm", "an exit sign", "a sign", "a first aid kit", "a hose", "a rope", "a chain",
    "a tarp", "a piano", "a guitar", "a violin", "a drum", "a keyboard instrument", "a microphone",
    "a ball", "a football", "a basketball", "a tennis racket", "a skateboard", "a bicycle",
    "a helmet", "a treadmill", "a dumbbell", "a yoga mat", "a punching bag", "a toy",
    "a teddy bear", "a doll", "a board game", "a puzzle", "a stroller", "a pram", "a pet bed",
    "a dog", "a cat", "a bird", "a fish", "an aquarium", "a birdcage", "a person", "a man",
    "a woman", "a child", "a baby", "people", "a robot", "a drone", "a car", "a truck", "a van",
    "a bus", "a motorcycle", "a scooter", "a boat", "a train", "a wheelchair", "a tree", "a bush",
    "grass", "a lawn", "a garden", "a hedge", "a flower bed", "leaves", "a rock", "a stone",
    "sand", "dirt", "mud", "water", "a puddle", "a pond", "a river", "the sky", "a cloud",
    "the sun", "snow", "a road", "a street", "a sidewalk", "a path", "a parking lot", "a driveway",
    "a bridge", "a fence", "a gate", "a wall of bricks", "a building", "a house", "a garage",
    "a shed", "a roof", "a balcony", "a porch", "a patio", "a deck", "a swimming pool",
    "a playground", "a swing", "a slide", "a bench in a park", "a street lamp", "a traffic light",
    "a traffic cone", "a mailbox", "a fire hydrant", "a bin bag", "a wheelbarrow", "a lawn mower",
    "a barbecue", "a garden hose", "a watering can", "a tent", "a flag", "a pole", "an antenna",
    "a solar panel",
)


def phrase_distribution(vectors: NDArray[np.floating], phrases: NDArray[np.floating],
                        temperature: float = AGREEMENT_TEMPERATURE) -> NDArray[np.float64]:
    """(M, N) softmax over the N phrases of each of M vectors' centred cosines with them, over
    T (the phrases normalised and their mean m taken from both sides; a zero vector: uniform)."""
    if temperature <= 0:
        raise ValueError("temperature must be > 0")
    v = np.asarray(vectors, np.float64)
    v = v.reshape(-1, v.shape[-1])
    p = _rows_unit(np.asarray(phrases, np.float64).reshape(-1, v.shape[1]))
    mean = p.mean(axis=0)
    empty = ~np.any(v, axis=1)
    logits = (_rows_unit(_rows_unit(v) - mean) @ _rows_unit(p - mean).T) / temperature
    logits[empty] = 0.0
    logits -= logits.max(axis=1, keepdims=True)
    weights = np.exp(logits)
    return weights / weights.sum(axis=1, keepdims=True)


def agreement(query: NDArray[np.floating], direction: NDArray[np.floating],
              phrases: NDArray[np.floating], temperature: float = AGREEMENT_TEMPERATURE) -> float:
    """The agreement of one target (the module doc): `query` (D,) a text embedding,
    `direction` (D,) the target cell's direction (zero where the cell holds nothing: the
    cell's distribution uniform), `phrases` (N, D) the embedded `NEGATIVE_PHRASES`."""
    q = np.asarray(query, np.float64).reshape(-1)
    d = np.asarray(direction, np.float64).reshape(-1)
    if d.shape != q.shape:
        raise ValueError(f"direction width {d.shape[0]} != query's {q.shape[0]}")
    if not (np.all(np.isfinite(q)) and np.linalg.norm(q) > 0 and np.all(np.isfinite(d))):
        raise ValueError("the query must be finite and non-zero, the direction finite")
    a, b = phrase_distribution(np.stack([q, d]), phrases, temperature)
    return math.log(max(float(a @ b), AGREEMENT_FLOOR))


def _rows_unit(v: NDArray[np.float64]) -> NDArray[np.float64]:
    norms = np.linalg.norm(v, axis=1, keepdims=True)
    return np.divide(v, norms, out=np.zeros_like(v), where=norms > 0)
