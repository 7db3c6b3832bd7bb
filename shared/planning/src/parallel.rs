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
    let threads = resolve_threads(threads).min(items.len());
    if threads <= 1 {
        return items.iter().map(f).collect();
    }
    let next = AtomicUsize::new(0);
    let mut out: Vec<Option<R>> = (0..items.len()).map(|_| None).collect();
    std::thread::scope(|scope| {
        let workers: Vec<_> = (0..threads)
            .map(|_| {
                scope.spawn(|| {
                    let mut local = Vec::new();
                    loop {
                        let k = next.fetch_add(1, Ordering::Relaxed);
                        let Some(x) = items.get(k) else { break };
                        local.push((k, f(x)));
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
