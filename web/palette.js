// One colour per vehicle, shared by the 3-D view, the plots and the fleet table so that a
// vehicle is recognisable everywhere. Chosen to stay distinct on the dark background.

const COLOURS = ['#4cc9f0', '#f72585', '#ffd166', '#06d6a0', '#f8961e', '#b388ff', '#90be6d', '#ff6b6b'];

const assigned = new Map();

/** The colour of a vehicle: fixed by the order in which names are first seen. */
export function colourOf(name) {
  if (!assigned.has(name)) assigned.set(name, COLOURS[assigned.size % COLOURS.length]);
  return assigned.get(name);
}

/** Registers names in a stable order (the hello's or the snapshot's) before anything is drawn. */
export function assignColours(names) {
  names.forEach(colourOf);
}
