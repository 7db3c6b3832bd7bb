//! Scoped worker threads for the planner's independent evaluations.

use std::num::NonZeroUsize;
use std::sync::atomic::{AtomicUsize, Ordering};

/// Worker count for a `threads` setting: 0 means every core.
pub fn resolve_threads(threads: usize) -> usize {
    match threads {
        0 => std::thread::available_parallelism().map_or(1, NonZeroUsize::get),
        t => t,
    }
}

/// `f` over `items` on up to `threads` scoped threads that pull indices from a shared counter
/// (costs differ between items). Results come back in item order, so they do not depend on the
/// thread count. A panic in `f` is propagated.
pub fn map<T, R, F>(threads: usize, items: &[T], f: F) -> Vec<R>
where
    T: Sync,
    R: Send,
    F: Fn(&T) -> R + Sync,
{
    map_longest_first(threads, items, |_| 0.0, f)
}

/// As [`map`], handing out the items in decreasing `cost` (ties in item order): the last items
/// taken are then the short ones, and the workers finish together instead of one idling through
/// another's long last item. `cost` is only a hint; results are the same for any.
pub fn map_longest_first<T, R, C, F>(threads: usize, items: &[T], cost: C, f: F) -> Vec<R>
where
    T: Sync,
    R: Send,
    C: Fn(&T) -> f64,
    F: Fn(&T) -> R + Sync,
{
    let threads = resolve_threads(threads).min(items.len());
    if threads <= 1 {
        return items.iter().map(f).collect();
    }
    let order = hand_out_order(&items.iter().map(cost).collect::<Vec<f64>>());
    let next = AtomicUsize::new(0);
    let mut out: Vec<Option<R>> = (0..items.len()).map(|_| None).collect();
    std::thread::scope(|scope| {
        let workers: Vec<_> = (0..threads)
            .map(|_| {
                scope.spawn(|| {
                    let mut local = Vec::new();
                    while let Some(&k) = order.get(next.fetch_add(1, Ordering::Relaxed)) {
                        local.push((k, f(&items[k])));
                    }
                    local
                })
            })
            .collect();
        for worker in workers {
            match worker.join() {
                Ok(local) => {
                    for (k, v) in local {
                        out[k] = Some(v);
                    }
                }
                Err(panic) => std::panic::resume_unwind(panic),
            }
        }
    });
    out.into_iter()
        .map(|v| v.expect("every item evaluated"))
        .collect()
}

/// Item indices by decreasing cost, ties (and NaN costs, last) in item order.
fn hand_out_order(costs: &[f64]) -> Vec<usize> {
    let key = |c: f64| if c.is_nan() { f64::NEG_INFINITY } else { c };
    let mut order: Vec<usize> = (0..costs.len()).collect();
    order.sort_by(|&a, &b| key(costs[b]).total_cmp(&key(costs[a])));
    order
}

/// Runs `f` on every item (each typically a disjoint `&mut` slab of one output) on up to
/// `threads` scoped threads. A panic in `f` is propagated.
pub fn for_each<T, F>(threads: usize, items: Vec<T>, f: F)
where
    T: Send,
    F: Fn(T) + Sync,
{
    let threads = resolve_threads(threads).min(items.len());
    if threads <= 1 {
        items.into_iter().for_each(f);
        return;
    }
    let queue = std::sync::Mutex::new(items.into_iter());
    std::thread::scope(|scope| {
        for _ in 0..threads {
            scope.spawn(|| {
                loop {
                    // A worker that panicked while holding the lock ends the others too; the
                    // scope then propagates its panic.
                    let Some(item) = queue.lock().ok().and_then(|mut q| q.next()) else {
                        break;
                    };
                    f(item);
                }
            });
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn results_keep_item_order_for_any_thread_count() {
        let items: Vec<u64> = (0..37).collect();
        let want: Vec<u64> = items.iter().map(|x| x * x + 1).collect();
        for threads in [0, 1, 2, 5, 64] {
            assert_eq!(
                map(threads, &items, |x| x * x + 1),
                want,
                "{threads} threads"
            );
        }
        assert!(map(3, &[] as &[u64], |x| *x).is_empty());
    }

    #[test]
    fn longest_first_hands_out_by_decreasing_cost_and_keeps_item_order() {
        assert_eq!(
            hand_out_order(&[1.0, 5.0, f64::NAN, 5.0, 0.0, 9.0]),
            vec![5, 1, 3, 0, 4, 2]
        );
        let items: Vec<u64> = (0..20).collect();
        for threads in [1, 2, 3] {
            let out = map_longest_first(threads, &items, |&x| (x % 7) as f64, |&x| x + 100);
            assert_eq!(out, (100..120).collect::<Vec<u64>>(), "{threads} threads");
        }
    }

    #[test]
    fn for_each_visits_every_slab_once() {
        for threads in [1, 2, 7] {
            let mut out = vec![0u32; 100];
            let slabs: Vec<(usize, &mut [u32])> = out.chunks_mut(9).enumerate().collect();
            for_each(threads, slabs, |(k, slab)| {
                for (i, v) in slab.iter_mut().enumerate() {
                    *v += (k * 9 + i) as u32;
                }
            });
            assert_eq!(out, (0..100).collect::<Vec<u32>>(), "{threads} threads");
        }
    }

    #[test]
    fn a_panic_in_a_worker_reaches_the_caller() {
        let items: Vec<u32> = (0..8).collect();
        let r = std::panic::catch_unwind(|| {
            map(2, &items, |&x| {
                assert!(x != 5, "item five");
                x
            })
        });
        assert!(r.is_err());
    }
}
