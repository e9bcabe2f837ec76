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
