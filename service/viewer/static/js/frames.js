// When the page's thread is free. A frame (requestAnimationFrame callbacks, style, layout,
// paint and the commit to the compositor) runs as one task, so a task posted from inside it
// runs once the frame has been handed over; posted from outside a frame, it runs at once.
// A request sent from there is not kept waiting by a frame: on a software renderer the commit
// alone holds the thread for most of a frame (measured in docs/viewer.md).
const channel = new MessageChannel();
let jobs = [];

channel.port1.onmessage = () => {
  const due = jobs;
  jobs = [];
  for (const job of due) job();
};

export function afterFrame(job) {
  jobs.push(job);
  if (jobs.length === 1) channel.port2.postMessage(null);
}

// The display's frame clock, from the animation frames the page gets: when the last one began
// and the interval between two (learnt from frames one interval apart; 60 Hz until then).
const clock = { last: null, interval: 1000 / 60 };

export function noteFrame(time) {
  if (clock.last !== null) {
    const gap = time - clock.last;
    if (gap > 0 && gap < 1.5 * clock.interval) clock.interval += 0.2 * (gap - clock.interval);
  }
  clock.last = time;
}

// The display's frame interval in ms (learnt from the page's animation frames).
export function frameInterval() { return clock.interval; }

// Milliseconds until the next frame is due (an estimate: frames begin on the display's clock).
export function msToNextFrame(now) {
  if (clock.last === null) return clock.interval;
  return clock.interval - ((now - clock.last) % clock.interval);
}
