"""PyTorch eager reference for `react-policy-server bench`: the same actor (LEARNING.md)
as the idiomatic torch.nn module a lab would write, one batch-1 step per tick under
no_grad, LSTM state carried. Prints one JSON line with per-tick latency percentiles."""
import argparse
import json
import time

import torch
from torch import nn


class Actor(nn.Module):
    def __init__(self, obs, act, hidden, lstm):
        super().__init__()
        self.ff = nn.Linear(obs, hidden)
        self.rec_in = nn.Linear(obs + act, hidden)
        self.lstm = nn.LSTM(hidden, lstm, batch_first=True)
        self.fc1 = nn.Linear(hidden + lstm, hidden)
        self.fc2 = nn.Linear(hidden, hidden)
        self.mean = nn.Linear(hidden, act)
        self.log_std = nn.Linear(hidden, act)

    def forward(self, obs, prev, state):
        f = torch.relu(self.ff(obs))
        r = torch.relu(self.rec_in(torch.cat([obs, prev], -1)))
        out, state = self.lstm(r, state)
        z = torch.relu(self.fc2(torch.relu(self.fc1(torch.cat([f, out], -1)))))
        return self.mean(z), self.log_std(z).clamp(-20, 2), state


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--hidden", type=int, default=512)
    p.add_argument("--lstm", type=int, default=512)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--ticks", type=int, default=5000)
    p.add_argument("--warmup", type=int, default=500)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    net = Actor(65, 2, a.hidden, a.lstm).eval()
    obs = torch.randn(1, 1, 65) * 0.3
    prev = torch.zeros(1, 1, 2)
    state = None
    times = []
    with torch.no_grad():
        for i in range(a.warmup + a.ticks):
            t0 = time.perf_counter_ns()
            mean, log_std, state = net(obs, prev, state)
            action = torch.tanh(mean)
            prev = action
            _ = action.tolist()
            dt = time.perf_counter_ns() - t0
            if i >= a.warmup:
                times.append(dt / 1e3)
    times.sort()
    q = lambda f: times[min(len(times) - 1, int(f * (len(times) - 1)))]
    print(json.dumps({"impl": "pytorch-eager", "torch": torch.__version__, "threads": a.threads,
                      "ticks": a.ticks, "p50_us": q(0.5), "p99_us": q(0.99), "max_us": times[-1]}))


if __name__ == "__main__":
    main()
